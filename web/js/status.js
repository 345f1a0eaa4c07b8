// The status panel: what the server says the loop is doing, with units.

import { fmt } from './plots.js';

const $ = (id) => document.getElementById(id);
/** 42 s, 3 min 5 s, 2 h 4 min. */
export function formatDuration(s) {
  if (!Number.isFinite(s) || s < 0) return '–';
  if (s < 60) return `${Math.floor(s)} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min ${Math.floor(s % 60)} s`;
  return `${Math.floor(s / 3600)} h ${Math.floor((s % 3600) / 60)} min`;
}
const us = (s) => (Number.isFinite(s) ? `${Math.round(s * 1e6)} µs` : '–');

function set(id, text, state) {
  const el = $(id);
  if (!el) return;
  if (el.textContent !== text) el.textContent = text;
  if (state !== undefined) el.dataset.state = state; else delete el.dataset.state;
}

export class StatusPanel {
  constructor() {
    this.state = null;
    this.estimateRows = '';
  }

  /** Renders a full state (GET api/state or a status event). */
  render(state) {
    this.state = state;
    const st = state.status || {};
    const loop = state.loop || {};
    const settings = state.settings || {};
    set('st-mode', st.mode ?? settings.mode ?? '–');
    set('st-active', st.active ?? '–');
    set('st-form', st.form ?? settings.pole_placement?.form ?? '–');
    set('st-ident', st.identification ?? '–', st.identification);
    set('st-converged', st.converged === undefined ? '–'
      : `${st.converged ? 'yes' : 'no'}${st.estimate_valid === false ? ' (estimate not valid)' : ''}`,
      st.converged ? 'ok' : undefined);
    set('st-ptrace', fmt(st.p_trace));
    set('st-excitation', `${fmt(st.excitation, 'V')}${st.prbs_withheld ? ' (PRBS withheld at the voltage limit)' : ''}`,
      st.prbs_withheld ? 'warn' : undefined);
    this.renderSupervisor(st);
    const fault = st.fault;
    set('st-fault', fault ? `${fault.reason}${fault.io && fault.io !== 'none' && fault.io !== 'ok' ? ` (${fault.io})` : ''}` : 'none',
      fault ? 'bad' : 'ok');
    const drv = state.driver || {};
    set('st-driver', drv.name ? `${drv.name}: ${drv.description || ''}` : '–');
    set('st-health', st.health ?? '–', st.health === 'running' ? 'ok' : st.health === 'fault' ? 'bad' : undefined);
    set('st-period', Number.isFinite(loop.period_s)
      ? `${fmt(loop.period_s, 's')} (${fmt(1 / loop.period_s, 'Hz', 4)})${loop.sched_fifo ? ', SCHED_FIFO' : ''}${loop.memory_locked ? ', mlockall' : ''}` : '–');
    set('st-jitter', `${us(loop.jitter_p50_s)} / ${us(loop.jitter_p99_s)} / ${us(loop.jitter_max_s)}`);
    set('st-compute', `${us(loop.compute_p50_s)} / ${us(loop.compute_max_s)}`);
    set('st-overruns', Number.isFinite(loop.overruns) ? String(loop.overruns) : '–', loop.overruns > 0 ? 'warn' : undefined);
    set('st-samples', Number.isFinite(loop.samples)
      ? `${loop.samples}${loop.dropped_records ? `, ${loop.dropped_records} dropped` : ''}` : '–');

    this.renderCommissioning(state.commissioning);

    // A latched STOP (the button, SIGUSR1, a fault): Resume releases it.
    const stopped = state.stopped;
    const resume = $('resume');
    if (resume) {
      resume.hidden = !stopped;
      resume.title = stopped ? `Stopped by ${stopped.by} at ${stopped.at}: release the STOP; the loop stays off until you choose a mode` : '';
    }
    const badgeMode = $('badge-mode');
    badgeMode.textContent = stopped ? 'STOPPED' : `mode ${st.mode ?? '–'} · active ${st.active ?? '–'}`;
    badgeMode.dataset.state = stopped ? 'bad' : st.mode === 'off' ? 'warn' : 'ok';
    const badgeHealth = $('badge-health');
    badgeHealth.textContent = fault ? `FAULT: ${fault.reason}` : (st.health ?? '–');
    badgeHealth.dataset.state = fault ? 'bad' : 'ok';
    document.getElementById('clear-fault').dataset.state = fault ? 'bad' : '';
    this.renderModel(state);
  }

  /** The header's model badge: identifying, or converged for how long and how sure. */
  renderModel(state) {
    const st = state.status || {};
    const sample = state.sample || {};
    const badge = $('badge-model');
    let text, kind, extra = '';
    if (st.converged) {
      const since = Number.isFinite(st.converged_since) && Number.isFinite(sample.t) ? sample.t - st.converged_since : NaN;
      // The gain estimates' spread: the b's standard deviations against the largest |b|.
      const est = sample.estimates || {}, std = sample.estimates_std || {};
      const bs = Object.keys(est).filter((k) => k[0] === 'b');
      const scale = Math.max(...bs.map((k) => Math.abs(est[k])));
      const spread = Math.max(...bs.map((k) => std[k]));
      const uncertainty = Number.isFinite(spread) && scale > 0 ? ` · b ± ${fmt(100 * spread / scale, '%', 2)}` : '';
      text = `converged${Number.isFinite(since) ? ` ${formatDuration(since)} ago` : ''}`;
      extra = uncertainty;
      kind = st.estimate_valid === false ? 'warn' : 'ok';
    } else if (st.identification && st.identification !== 'off') {
      text = `identifying (${st.identification})`;
      kind = 'warn';
    } else {
      text = 'model not identified';
      kind = '';
    }
    // The spread in a span of its own: a phone's header has no room for it (the tooltip has).
    if (badge.dataset.text !== text + extra) {
      badge.dataset.text = text + extra;
      const more = document.createElement('span');
      more.className = 'badge-extra';
      more.textContent = extra;
      badge.replaceChildren(text, more);
      badge.title = `The estimated model: ${text}${extra}`;
    }
    badge.dataset.state = kind;
  }

  /** The supervisor's judgement: a fall-back and its reason, a refused design, an order to try. */
  renderSupervisor(st) {
    if (st.design === undefined) return;
    const fallbackWhy = {
      overshoot: 'a step overshot far beyond the design',
      oscillation: 'an oscillation that does not die out',
      chatter: 'the output chattering between its limits',
      invalid_model: 'every design refused for a convergence window',
    };
    const designWhy = {
      not_finite: 'estimate not finite',
      ill_conditioned: 'ill-conditioned (a pole-zero cancellation)',
      wrong_gain_sign: 'the estimate has the wrong gain sign',
      unstable_controller: 'the controller would be unstable on its own',
      not_robust: 'the estimate is too uncertain for this design',
    };
    const parts = [];
    let state = 'ok';
    if (st.fallback && st.fallback !== 'ok') {
      const next = st.fallback_final ? '; fell back twice: the PD stays until a mode is chosen'
        : st.reidentifying ? '; identifying again' : '';
      parts.push(`fell back to the PD: ${fallbackWhy[st.fallback] || st.fallback}${next}`);
      state = 'warn';
    }
    if (st.design !== 'ok') {
      parts.push(`design refused: ${designWhy[st.design] || st.design}`);
      state = 'warn';
    }
    if (st.suggested_order) {
      parts.push(`try estimator order ${st.suggested_order}: order ${st.suggested_order - 1} keeps designing unstable controllers`);
      state = 'warn';
    }
    set('st-supervisor', parts.length ? parts.join('; ') : 'design ok', state);
  }

  /** The commissioning check: running, its last verdict with the figures, or what it unlocks. */
  renderCommissioning(c) {
    if (!c) return;
    const last = c.last && c.last.result;
    let text;
    let state;
    if (c.running) {
      text = 'running… (STOP or any command ends it)';
      state = 'warn';
    } else if (last) {
      const v = last.verdict;
      const figures = [];
      if (Number.isFinite(last.breakaway_pos_v)) figures.push(`break-away +${fmt(last.breakaway_pos_v, 'V', 2)} / ${fmt(last.breakaway_neg_v, 'V', 2)}`);
      if (Number.isFinite(last.moved_pos_rad)) figures.push(`moved ${fmt(last.moved_pos_rad, 'rad', 3)} / ${fmt(last.moved_neg_rad, 'rad', 3)}`);
      if (Number.isFinite(last.noise_rad)) figures.push(`noise ${fmt(last.noise_rad, 'rad', 2)}`);
      const why = {
        passed: 'passed',
        reversed: 'FAILED: moved the wrong way both times: reverse sensor_gain or actuator_gain',
        dead_sensor: 'FAILED: the reading never changed: check the sensor wiring and supply',
        no_motion: 'FAILED: nothing moved at the largest voltage: amplifier off or disconnected, or the rig is blocked',
        one_way: 'FAILED: moved one way only: at an end stop, or backlash',
        implausible: 'FAILED: moved far more than a small push should: check sensor_gain',
        noisy: 'FAILED: the reading at rest varies too much: sensor noise, or the rig was still moving',
        aborted: 'stopped before the end',
      }[v] || v;
      text = `${why}${figures.length ? ` (${figures.join(', ')})` : ''}${c.last.time ? `, ${c.last.time}` : ''}`;
      state = v === 'passed' ? 'ok' : v === 'aborted' ? 'warn' : 'bad';
    } else {
      text = c.required ? 'required before PD or adaptive control on this rig: not run yet' : 'not run (optional on the simulator)';
      state = c.required ? 'warn' : '';
    }
    set('commission-result', text, state);
    const run = $('commission-run');
    if (run) run.classList.toggle('primary', Boolean(c.required && !c.passed));
  }

  /** Stream connection state and stream statistics. */
  connection(stateName, batches, clients) {
    const conn = $('conn');
    conn.textContent = stateName;
    conn.dataset.state = stateName;
    set('st-stream', `${stateName}, ${batches} batches${Number.isFinite(clients) ? `, ${clients} clients` : ''}`,
      stateName === 'connected' ? 'ok' : 'warn');
  }

  /** Newest values from the history and the estimates against the true values. */
  live(history, latencyP50, latencyP95) {
    set('st-latency', Number.isFinite(latencyP95) ? `${Math.round(latencyP50)} ms / ${Math.round(latencyP95)} ms` : '–');
    if (!history.size) return;
    const v = (n) => history.latest(n);
    set('lt-t', fmt(v('t'), 's', 7));
    set('lt-ry', `${fmt(v('r'), 'rad')} / ${fmt(v('y'), 'rad')}`);
    set('lt-u', `${fmt(v('u'), 'V')} / ${fmt(v('prbs'), 'V')}`);
    set('lt-e', fmt(v('e'), 'rad'));
    const truth = (this.state && this.state.true_parameters) || {};
    const names = ['a1', 'a2', 'a3', 'b1', 'b2', 'b3'].filter((n) => history.has(n));
    const tbody = document.querySelector('#estimates tbody');
    if (this.estimateRows !== names.join()) {
      this.estimateRows = names.join();
      tbody.innerHTML = names.map((n) =>
        `<tr data-param="${n}"><th scope="row">${n}</th><td class="est"></td><td class="true"></td><td class="err"></td><td class="std"></td></tr>`).join('');
    }
    for (const row of tbody.rows) {
      const n = row.dataset.param;
      const est = v(n), tru = truth[n];
      row.cells[1].textContent = fmt(est, '', 6);
      row.cells[1].dataset.value = String(est);
      row.cells[2].textContent = typeof tru === 'number' ? fmt(tru, '', 6) : 'n/a';
      // Relative to the largest true value of its group (a or b), as the convergence test
      // of the supervisor measures it: a true a3 of 1e-53 must not make a huge percentage.
      const group = names.filter((m) => m[0] === n[0]).map((m) => Math.abs(truth[m])).filter(Number.isFinite);
      const scale = group.length ? Math.max(...group) : NaN;
      const rel = typeof tru === 'number' && scale > 0 ? (est - tru) / scale : NaN;
      row.cells[3].textContent = Number.isFinite(rel) ? `${(Math.abs(rel) < 5e-5 ? 0 : rel * 100).toFixed(2)} %` : '–';
      row.cells[3].dataset.state = Number.isFinite(rel) ? (Math.abs(rel) < 0.02 ? 'ok' : 'warn') : '';
      row.cells[4].textContent = fmt(v(`${n}_std`), '', 2);  // '–' before the first update
    }
  }
}
