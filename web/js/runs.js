// The list of recorded runs (GET api/runs) with a download link for each log.

import { getRuns, runLogUrl } from './api.js';
import { fmt } from './plots.js';

function cell(row, text) {
  const td = row.insertCell();
  td.textContent = text;
  return td;
}

function result(run) {
  const s = run.summary || {};
  const parts = [];
  if (run.failure) parts.push(`${run.state === 'failed' ? 'failed' : 'note'}: ${run.failure}`);
  if (s.step) {
    const st = s.step;
    const size = Math.abs(st.to - st.from);
    // An overshoot of a step not well above the noise is a percentage of noise.
    if (Number.isFinite(st.noise) && size < 5 * st.noise) {
      parts.push(`overshoot not reported: the step (${fmt(size, 'rad', 3)}) is less than 5 × the noise (${fmt(st.noise, 'rad', 2)})`);
    } else {
      parts.push(`overshoot ${fmt(st.overshoot_pct, '%', 3)}`);
    }
    parts.push(st.settling_time === null || st.settling_time === undefined
      ? 'settling: did not settle within the run (2 % band)' : `settling ${fmt(st.settling_time, 's', 3)} (2 % band)`);
    parts.push(`steady error ${fmt(st.steady_state_error, 'rad', 3)}`);
    if (st.prbs_on) parts.push('warning: the PRBS was on, so its excitation is part of these figures');
  } else if (s.final_sample && s.final_sample.estimates) {
    const std = s.final_sample.estimates_std || {};
    parts.push(Object.entries(s.final_sample.estimates).map(([k, v]) =>
      `${k} ${fmt(v, '', 4)}${Number.isFinite(std[k]) ? ` ± ${fmt(std[k], '', 2)}` : ''}`).join(', '));
  }
  if (Array.isArray(s.events)) {
    // An experiment: when its events met the loop, and what ended it early.
    const applied = s.events.filter((e) => e.applied_t !== null && e.applied_t !== undefined);
    const late = Math.max(0, ...applied.map((e) => e.late_samples));
    parts.push(`${applied.length}/${s.events.length} events applied${applied.length ? (late ? `, up to ${late} samples late` : ', each at its sample') : ''}`);
    if (s.ended_by) parts.push(`ended by ${s.ended_by}`);
    if (Array.isArray(s.steps) && s.steps.length) parts.push(`${s.steps.length} setpoint step${s.steps.length > 1 ? 's' : ''}`);
  }
  if (Array.isArray(s.faults) && s.faults.length) {
    const f = s.faults[0];
    parts.push(`${s.faults.length} fault${s.faults.length > 1 ? 's' : ''} (first: ${f.reason} at ${fmt(f.t, 's')})`);
  }
  return parts.join('; ');
}

export class RunsList {
  /** hooks: view(run) opens its log in the plots; overlay(run, on) adds it to the step overlay
   * (resolves to false when it could not); overlaid(id) says whether it is there; listed(runs)
   * sees every list fetched. */
  constructor(table, hooks = {}) {
    this.hooks = { view: () => {}, overlay: async () => true, overlaid: () => false, listed: () => {}, ...hooks };
    this.tbody = table.tBodies[0];
    this.loading = false;
    this.again = false;
    this.signature = '';
  }

  /** Fetches the list again (on connecting, and on every run event of the stream). */
  async refresh() {
    if (this.loading) { this.again = true; return; }
    this.loading = true;
    let runs = null;
    try { runs = await getRuns(); } catch { /* the stream shows the connection state */ }
    this.loading = false;
    if (runs) {
      this.render(runs);
      this.hooks.listed(runs);
    }
    if (this.again) { this.again = false; this.refresh(); }
  }

  /** The active run as the status events show it: its row's progress, without a request. */
  progress(run) {
    if (!run || typeof run.id !== 'number') return;
    const row = this.tbody.querySelector(`tr[data-run-id="${run.id}"]`);
    if (!row) { this.refresh(); return; }  // started in another tab: its run event may be on the way
    const text = `${run.samples}/${run.samples_wanted}`;
    if (row.cells[3] && row.cells[3].textContent !== text) row.cells[3].textContent = text;
    if (row.dataset.state !== run.state) this.refresh();
  }

  render(runs) {
    const signature = JSON.stringify(runs.map((r) => [r.id, r.state, r.samples]));
    if (signature === this.signature) return;
    this.signature = signature;
    const tbody = this.tbody;
    while (tbody.rows.length) tbody.deleteRow(0);
    if (!runs.length) {
      const row = tbody.insertRow();
      const td = cell(row, 'no runs yet');
      td.colSpan = 7;
      td.className = 'small';
      return;
    }
    for (const run of runs.slice().sort((a, b) => b.id - a.id)) {
      const row = tbody.insertRow();
      row.dataset.runId = String(run.id);
      row.dataset.state = run.state;
      cell(row, String(run.id));
      const req = run.request || {};
      const step = run.summary && run.summary.step;
      const experiment = run.kind === 'experiment' ? (req.experiment || {}) : null;
      const duration = fmt(experiment ? experiment.duration : req.duration ?? (run.kind === 'prbs' ? 20 : 10), 's');
      cell(row, run.kind === 'step' ? `step ${step ? `${fmt(step.from, '', 4)} → ${fmt(step.to, 'rad', 4)}` : `to ${fmt(req.to, 'rad')}`}, ${duration}`
        : experiment ? `experiment${experiment.name ? ` ${experiment.name}` : ''}, ${duration}`
          : `${run.kind}, ${duration}${req.amplitude !== undefined ? `, ${fmt(req.amplitude, 'V')}` : ''}`);
      cell(row, run.state).className = `run-state ${run.state}`;
      cell(row, `${run.samples}/${run.samples_wanted}`);
      cell(row, result(run)).className = 'small';
      const link = cell(row, '');
      if (run.samples > 0 || run.state === 'done' || run.state === 'interrupted') {
        const a = document.createElement('a');
        a.href = runLogUrl(run.id);
        a.download = `run-${run.id}-${run.kind}.csv`;
        a.textContent = 'CSV';
        a.setAttribute('aria-label', `download the log of run ${run.id} (CSV)`);
        link.appendChild(a);
        const view = document.createElement('button');
        view.type = 'button';
        view.className = 'secondary small-button';
        view.textContent = 'view';
        view.title = `open the log of run ${run.id} in the plots`;
        view.addEventListener('click', () => this.hooks.view(run));
        link.append(' ', view);
      }
      const overlay = cell(row, '');
      if (run.kind === 'step' && run.state === 'done' && run.samples > 1) {
        const box = document.createElement('input');
        box.type = 'checkbox';
        box.checked = this.hooks.overlaid(run.id);
        box.setAttribute('aria-label', `run ${run.id} in the step overlay`);
        box.addEventListener('change', async () => {
          box.disabled = true;
          const ok = await this.hooks.overlay(run, box.checked);
          if (!ok) box.checked = false;
          box.disabled = false;
        });
        overlay.appendChild(box);
      }
    }
  }
}
