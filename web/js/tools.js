// Tuning tools: the log viewer (a recorded run, or a CSV log dropped onto the page, in the
// same plots, paused, with zoom and cursor values), the step-response overlay (recorded step
// runs normalized to their step, each beside the step response its design promised), and
// export of the visible plots as PNG and of the visible window's samples as CSV.

/* global uPlot */

import { runExperiment, startRun } from './api.js';
import { History } from './history.js';
import { fmt, tickLabels } from './plots.js';

const api = (path) => fetch(path, { cache: 'no-store', headers: { Accept: 'application/json' } });

/**
 * A SelfTune CSV log (of `selftune run --csv` or a recorded run): its numeric columns, in
 * the order of the header, and the comment lines. Text columns (mode, design, ...) are left
 * out; a cell that is not a number is a gap. Throws with a plain message if it is not one.
 */
export function parseLog(text) {
  const lines = text.split(/\r?\n/);
  const comments = [];
  let header = null;
  const rows = [];
  for (const line of lines) {
    if (!line) continue;
    if (line.startsWith('#')) { comments.push(line); continue; }
    const cells = line.split(',');
    if (!header) { header = cells.map((c) => c.trim()); continue; }
    rows.push(cells);
  }
  if (!header || !header.includes('t') || !header.includes('y')) {
    throw new Error('not a SelfTune log: the header has no t and y columns');
  }
  if (!rows.length) throw new Error('the log has no samples');
  const numeric = header.map((name, c) => rows.slice(0, 50).some((r) => r[c] !== undefined && r[c] !== '' && Number.isFinite(Number(r[c]))));
  const columns = {};
  header.forEach((name, c) => {
    if (!numeric[c] || name === '') return;
    columns[name] = rows.map((r) => {
      const v = r[c] === undefined || r[c] === '' ? NaN : Number(r[c]);
      return Number.isFinite(v) ? v : null;
    });
  });
  const t = columns.t;
  for (let i = 1; i < t.length; i++) {
    if (!(t[i] > t[i - 1])) throw new Error(`the log's time goes back at row ${i + 1}`);
  }
  return { columns, comments, rows: rows.length };
}

/** A History holding a whole log at full resolution (up to 200 000 samples, then 0.1 s min/max). */
export function logHistory(log) {
  const history = new History(Math.min(200000, Math.max(1000, log.rows)));
  const chunk = { ...log.columns, count: log.rows, level: 'raw', n0: 0 };
  history.load([chunk], { server: 'log', next_n: log.rows });
  return history;
}

/**
 * An experiment for a rig: without the simulator's plant settings (at the top and in events;
 * an event left with nothing but its time is dropped). `dropped` names what was taken out, or ''.
 */
export function forRig(doc) {
  const rig = { ...doc };
  const dropped = [];
  if ('plant' in rig) { delete rig.plant; dropped.push('plant'); }
  if (Array.isArray(doc.events)) {
    rig.events = [];
    doc.events.forEach((event, i) => {
      if (!event || typeof event !== 'object' || !('plant' in event)) { rig.events.push(event); return; }
      const { plant, ...rest } = event;
      dropped.push(`events[${i}].plant`);
      if (Object.keys(rest).some((k) => k !== 't')) rig.events.push(rest);
    });
  }
  return { rig, dropped: dropped.join(', ') };
}

/** Downloads text or a blob under a file name. */
function download(name, content, type) {
  const blob = content instanceof Blob ? content : new Blob([content], { type });
  const a = document.createElement('a');
  a.href = URL.createObjectURL(blob);
  a.download = name;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 10000);
}

export class Tools {
  /** plots: the Plots; live: the live History; elements: the banner, buttons and file inputs it drives. */
  constructor(plots, live, elements) {
    this.plots = plots;
    this.live = live;
    this.el = elements;
    this.viewing = null;   // {label, history} while a log is shown
    this.overlay = null;   // the overlay's uPlot
    this.selected = new Map();  // run id -> {run, t, y}
    this.bindDrop();
    elements.back.addEventListener('click', () => this.closeLog());
    elements.png.addEventListener('click', () => this.exportPng());
    elements.csv.addEventListener('click', () => this.exportCsv());
    elements.file.addEventListener('change', () => {
      const f = elements.file.files[0];
      if (f) this.openFile(f);
      elements.file.value = '';
    });
    elements.experiment.addEventListener('change', () => {
      const f = elements.experiment.files[0];
      if (f) this.runExperimentFile(f);
      elements.experiment.value = '';
    });
    this.driver = () => '';  // set by main.js: the server's driver name
  }

  bindDrop() {
    const zone = document.body;
    zone.addEventListener('dragover', (e) => {
      if (![...(e.dataTransfer?.types || [])].includes('Files')) return;
      e.preventDefault();
      zone.classList.add('dropping');
    });
    zone.addEventListener('dragleave', (e) => { if (e.target === zone || !zone.contains(e.relatedTarget)) zone.classList.remove('dropping'); });
    zone.addEventListener('drop', (e) => {
      zone.classList.remove('dropping');
      const f = e.dataTransfer && e.dataTransfer.files[0];
      if (!f) return;
      e.preventDefault();
      this.openFile(f);
    });
  }

  say(text, kind = 'ok') {
    this.el.message.textContent = text;
    this.el.message.dataset.kind = kind;
  }

  async openFile(file) {
    if (file.size > 200e6) return this.say(`${file.name}: ${fmt(file.size / 1e6, 'MB', 3)} is more than this page opens (200 MB)`, 'error');
    try {
      this.show(parseLog(await file.text()), `file ${file.name}`);
    } catch (e) {
      this.say(`${file.name}: ${e.message}`, 'error');
    }
  }

  /**
   * Runs an experiment file (the JSON of `selftune run`). On the simulator: in virtual time on
   * the server, then its log opens in the viewer. On a rig, after a confirmation: its events in
   * real time as a recorded run (the motor moves; STOP ends it), opened in the viewer when it
   * ends; or, if declined, on the simulator as above.
   */
  async runExperimentFile(file) {
    let doc;
    try {
      doc = JSON.parse(await file.text());
    } catch (e) {
      return this.say(`${file.name}: not JSON (${e.message})`, 'error');
    }
    const driver = this.driver();
    if (driver && driver !== 'sim') {
      if (!doc || typeof doc !== 'object' || Array.isArray(doc)) return this.say(`${file.name}: not an experiment (a JSON object)`, 'error');
      const { rig, dropped } = forRig(doc);
      const events = Array.isArray(rig.events) ? rig.events.length : 0;
      const question = `Run ${doc.name || file.name} on the rig (${driver}) in real time?\n\n`
        + `The motor moves for ${fmt(Number(doc.duration), 's')}: the file's settings first, then ${events} event${events === 1 ? '' : 's'} at their times. `
        + 'STOP (Esc), mode off or a fault ends it before its next event.'
        + (dropped ? `\n\nThe file's simulator plant settings (${dropped}) do not apply to a rig and are left out.` : '');
      if (window.confirm(question)) return this.runOnRig(rig, file.name);
      if (!window.confirm(`Run ${file.name} on the simulator instead, in virtual time? The rig does not move.`)) {
        return this.say(`${file.name}: not run`, '');
      }
    }
    this.say(`running ${file.name} on the simulator…`, 'pending');
    try {
      const result = await runExperiment(doc);
      const s = result.summary || {};
      const label = `experiment ${result.name || file.name}`;
      this.show(parseLog(result.csv), label);
      const facts = [`${result.samples} samples`];
      if (Number.isFinite(s.converged_at)) facts.push(`converged at ${fmt(s.converged_at, 's')}`);
      if (s.fault) facts.push(`fault: ${s.fault.reason} at ${fmt(s.fault.t, 's')}`);
      this.say(`${file.name} ran on the simulator: ${facts.join(', ')}`, s.fault ? 'error' : 'ok');
    } catch (e) {
      this.say(`${file.name}: ${e.message}`, 'error');
    }
  }

  async runOnRig(experiment, fileName) {
    try {
      const run = await startRun({ kind: 'experiment', experiment });
      this.rigRun = run.id;
      this.say(`${fileName}: recording as run ${run.id} on the rig; it opens here when it ends`, 'pending');
    } catch (e) {
      this.say(`${fileName}: ${e.field ? `${e.field}: ` : ''}${e.message}`, 'error');
    }
  }

  /** The runs as listed: the rig experiment started here opens in the viewer once it ends. */
  runsChanged(runs) {
    if (this.rigRun === undefined) return;
    const run = runs.find((r) => r.id === this.rigRun);
    if (!run || run.state === 'pending' || run.state === 'recording') return;
    this.rigRun = undefined;
    const s = run.summary || {};
    const applied = (s.events || []).filter((e) => e.applied_t !== null).length;
    const facts = [`${run.state}`, `${applied}/${(s.events || []).length} events applied`];
    if (s.ended_by) facts.push(`ended by ${s.ended_by}`);
    this.openRun(run).then(() => this.say(`run ${run.id} (experiment): ${facts.join(', ')}`, run.state === 'done' ? 'ok' : 'error'));
  }

  /** Opens a recorded run's log in the plots. */
  async openRun(run) {
    this.say(`loading run ${run.id}…`, 'pending');
    try {
      const res = await api(`api/runs/${run.id}/log.csv`);
      if (!res.ok) throw new Error(`HTTP ${res.status}`);
      this.show(parseLog(await res.text()), `run ${run.id} (${run.kind})`);
    } catch (e) {
      this.say(`run ${run.id}: ${e.message}`, 'error');
    }
  }

  show(log, label) {
    const history = logHistory(log);
    this.viewing = { label, history };
    this.plots.showHistory(history);
    this.el.banner.hidden = false;
    this.el.label.textContent = `Viewing ${label}: ${log.rows} samples, t ${fmt(history.oldestTime(), 's')} to ${fmt(history.latest('t'), 's')}`;
    this.say('');
  }

  closeLog() {
    this.viewing = null;
    this.el.banner.hidden = true;
    this.plots.showHistory(this.live);
  }

  /** The plots as they are shown, one PNG, captions above each. */
  exportPng() {
    const figures = [...document.querySelectorAll('.plots figure.plot')].filter((f) => f.offsetParent && f.querySelector('canvas'));
    const ratio = window.devicePixelRatio || 1;
    const canvases = figures.map((f) => f.querySelector('canvas'));
    const width = Math.max(...canvases.map((c) => c.width));
    const caption = Math.round(22 * ratio);
    const height = canvases.reduce((h, c) => h + c.height + caption, 0);
    const out = document.createElement('canvas');
    out.width = width;
    out.height = height;
    const ctx = out.getContext('2d');
    ctx.fillStyle = '#fff';
    ctx.fillRect(0, 0, width, height);
    let y = 0;
    figures.forEach((f, i) => {
      ctx.fillStyle = '#333';
      ctx.font = `${Math.round(14 * ratio)}px sans-serif`;
      ctx.fillText(f.querySelector('figcaption').textContent, 6 * ratio, y + 16 * ratio);
      y += caption;
      ctx.drawImage(canvases[i], 0, y);
      y += canvases[i].height;
    });
    out.toBlob((blob) => download(`selftune-plots-${this.stamp()}.png`, blob, 'image/png'), 'image/png');
  }

  /** Every sample of the visible window (all columns), as CSV. */
  exportCsv() {
    const history = this.viewing ? this.viewing.history : this.live;
    const [t0, t1] = this.plots.x;
    const { names, rows, coarseBefore } = history.rows(t0, t1);
    const lines = [`# SelfTune dashboard export: ${this.viewing ? this.viewing.label : 'live'}, t ${t0} to ${t1} s`];
    if (coarseBefore !== null) lines.push(`# rows before t = ${coarseBefore} s are the first and last extreme of each 0.1 s, not samples`);
    lines.push(names.join(','));
    for (const row of rows) lines.push(row.map((v) => (Number.isNaN(v) ? '' : String(v))).join(','));
    download(`selftune-window-${this.stamp()}.csv`, `${lines.join('\n')}\n`, 'text/csv');
    return rows.length;
  }

  stamp() { return new Date().toISOString().replace(/[:.]/g, '-').slice(0, 19); }

  /** Adds or removes a step run from the overlay. */
  async toggleOverlay(run, on) {
    if (!on) {
      this.selected.delete(run.id);
    } else {
      try {
        const res = await api(`api/runs/${run.id}/log.csv`);
        if (!res.ok) throw new Error(`HTTP ${res.status}`);
        const log = parseLog(await res.text());
        this.selected.set(run.id, { run, t: log.columns.t, y: log.columns.y });
      } catch (e) {
        this.say(`run ${run.id}: ${e.message}`, 'error');
        return false;
      }
    }
    this.drawOverlay();
    return true;
  }

  drawOverlay() {
    const card = this.el.overlay;
    if (this.overlay) { this.overlay.destroy(); this.overlay = null; }
    card.hidden = this.selected.size === 0;
    if (!this.selected.size) return;
    const palette = ['#1565c0', '#c62828', '#2e7d32', '#6a1b9a', '#ef6c00', '#00838f', '#6d4c41', '#ad1457'];
    const entries = [...this.selected.values()];
    const Ts = Math.min(...entries.map((e) => (e.t.length > 1 ? e.t[1] - e.t[0] : 1)));
    const length = Math.max(...entries.map((e) => e.t.length), ...entries.map((e) => (e.run.summary?.designed_step?.y || []).length));
    const x = Array.from({ length }, (_, k) => k * Ts);
    const series = [{ label: 't − step (s)', value: (u, v) => fmt(v, 's', 4) }];
    const data = [x];
    const notes = [];
    entries.forEach((e, i) => {
      const step = e.run.summary?.step;
      const color = palette[i % palette.length];
      const from = step ? step.from : e.y[0], to = step ? step.to : e.run.request?.to;
      const size = to - from;
      // Resampled onto the shared axis by index: every run of one server has its period.
      const measured = x.map((tx) => {
        const k = Math.round((tx) / (e.t[1] - e.t[0] || Ts));
        return k < e.y.length && Number.isFinite(e.y[k]) && size !== 0 ? (e.y[k] - from) / size : null;
      });
      series.push({ label: `run ${e.run.id} measured`, stroke: color, width: 2, value: (u, v) => fmt(v, '', 4) });
      data.push(measured);
      const designed = e.run.summary?.designed_step;
      if (designed && Array.isArray(designed.y)) {
        const dTs = e.t[1] - e.t[0] || Ts;
        series.push({ label: `run ${e.run.id} designed (ζ ${designed.zeta}, ωn ${designed.wn}, ${designed.form})`, stroke: color, width: 1.5, dash: [6, 4], value: (u, v) => fmt(v, '', 4) });
        data.push(x.map((tx) => { const k = Math.round(tx / dTs); return k < designed.y.length ? designed.y[k] : null; }));
      } else {
        notes.push(`run ${e.run.id}: no designed response (${designed?.why || 'not recorded'})`);
      }
    });
    const body = card.querySelector('.plot-body');
    this.overlay = new uPlot({
      width: Math.max(300, body.clientWidth), height: 260,
      scales: { x: { time: false }, v: { auto: true } },
      axes: [{ label: 't − step (s)', labelSize: 14, size: 36 }, { scale: 'v', label: 'y normalized to the step', labelSize: 16, size: 62, values: tickLabels }],
      series: series.map((s, i) => (i === 0 ? s : { ...s, scale: 'v', points: { show: false }, spanGaps: false })),
      cursor: { drag: { x: true, y: false } },
    }, data, body);
    card.querySelector('.overlay-notes').textContent = notes.join('; ');
    card.dataset.series = String(series.length - 1);
  }
}
