// The controls: each form, toggle or button sends one API command and shows the answer.
//
// Inputs carry data-field, the command's dotted path ("estimator.lambda"), which is also the
// setting's path in the server's settings: sync() writes the server's values into every input
// the user is not editing. An input being edited is "dirty" until it is sent (or Esc).
// A 400 answer names the field; the message is shown beside that input.

import { getState, sendCommand, startRun, stopNow } from './api.js';
import { FIELDS, HELP, check, hint } from './fields.js';

const ANSWER_CLEAR_MS = 6000;

export function getPath(obj, path) {
  return path.split('.').reduce((o, k) => (o && typeof o === 'object' ? o[k] : undefined), obj);
}

function setPath(obj, path, value) {
  const keys = path.split('.');
  let o = obj;
  for (const k of keys.slice(0, -1)) o = o[k] = o[k] || {};
  o[keys[keys.length - 1]] = value;
  return obj;
}

function inputValue(input) {
  if (input.type === 'checkbox') return input.checked;
  if (input.dataset.number !== undefined) return input.value.trim() === '' ? null : Number(input.value.trim());
  return input.value;
}

function show(value) {
  return typeof value === 'number' ? String(Number(value.toPrecision(12))) : String(value ?? '');
}

export class Controls {
  /** onRunStarted(run) after a run was created. */
  constructor(root, { onRunStarted = () => {} } = {}) {
    this.root = root;
    this.settings = null;
    this.seq = -1;
    this.onRunStarted = onRunStarted;
    for (const form of root.querySelectorAll('form.cmd')) this.bindForm(form);
    for (const [id, text] of Object.entries(HELP)) {
      const el = document.getElementById(id);
      if (el) (el.closest('label') || el).title = text;
    }
    this.bindStop();
  }

  /** The local check of a number input: shows its error or warning; true when it may be sent. */
  checkInput(input) {
    if (input.dataset.number === undefined || !FIELDS[input.dataset.field]) return true;
    const result = check(input.dataset.field, { text: input.value }, this.settings);
    const el = document.getElementById(input.getAttribute('aria-describedby'));
    if (result.error) {
      input.setAttribute('aria-invalid', 'true');
      if (el) { el.textContent = result.error; el.dataset.kind = 'error'; }
      return false;
    }
    input.removeAttribute('aria-invalid');
    if (el) { el.textContent = result.warning || ''; el.dataset.kind = result.warning ? 'warning' : ''; }
    return true;
  }

  /** The range beside every input, from the server's settings (wn's depends on the period). */
  showRanges() {
    for (const input of this.root.querySelectorAll('input[data-number][data-field]')) {
      const range = input.parentElement.querySelector('.range');
      const text = hint(input.dataset.field, this.settings);
      if (range && range.textContent !== text) range.textContent = text;
    }
  }

  fieldInputs(form) { return [...form.querySelectorAll('input[data-field]')]; }

  bindForm(form) {
    for (const input of this.fieldInputs(form)) {
      if (input.type === 'hidden') continue;
      const error = document.createElement('span');
      error.className = 'field-error';
      error.id = `err-${form.id}-${input.dataset.field.replace(/\W/g, '-')}`;
      error.setAttribute('aria-live', 'polite');
      (input.closest('label') || input).after(error);
      input.setAttribute('aria-describedby', error.id);
      const info = FIELDS[input.dataset.field];
      if (info && input.dataset.number !== undefined) {
        const label = input.closest('label');
        if (label) label.title = info.help;
        const range = document.createElement('span');
        range.className = 'range';
        input.after(range);
      }
      if (input.type === 'checkbox') {
        input.addEventListener('change', async () => {
          const cmd = setPath({}, input.dataset.field, input.checked);
          input.dataset.pending = '1';  // no status event may flip it back meanwhile
          try { await this.send(form, cmd, [input]); } finally { delete input.dataset.pending; }
          if (this.settings) this.syncInput(input, this.settings);
        });
      } else {
        if (form.dataset.kind === 'command') {
          input.addEventListener('input', () => { input.dataset.dirty = '1'; input.classList.add('dirty'); });
        }
        input.addEventListener('input', () => this.checkInput(input));
        // Esc in a field puts its edit back, and is STOP as everywhere (the document's handler):
        // the focus is often still in the setpoint field as the motor moves.
        input.addEventListener('keydown', (e) => {
          if (e.key === 'Escape') this.revert(input);
        });
      }
    }
    for (const group of form.querySelectorAll('.seg[data-field]')) {
      for (const button of group.querySelectorAll('button')) {
        button.setAttribute('aria-pressed', 'false');
        button.addEventListener('click', () => this.send(form, setPath({}, group.dataset.field, button.value), []));
      }
    }
    for (const button of form.querySelectorAll('button[data-send]')) {
      button.addEventListener('click', () => this.send(form, JSON.parse(button.dataset.send), []));
    }
    form.addEventListener('submit', (e) => {
      e.preventDefault();
      const inputs = this.fieldInputs(form).filter((i) => i.type !== 'checkbox');
      // Checked here first: a letter, an empty field or a value out of range is not sent.
      const bad = inputs.filter((i) => !this.checkInput(i));
      if (bad.length) {
        this.answer(form.querySelector('.answer'), 'not sent: correct the field above', 'error');
        bad[0].focus();
        return;
      }
      const body = {};
      for (const input of inputs) setPath(body, input.dataset.field, inputValue(input));
      if (form.dataset.kind === 'run') this.run(form, body, inputs);
      else this.send(form, body, inputs);
    });
  }

  bindStop() {
    const stop = document.getElementById('stop');
    const clear = document.getElementById('clear-fault');
    const answer = document.getElementById('stop-answer');
    const resume = document.getElementById('resume');
    stop.addEventListener('click', () => this.stop(answer));
    resume.addEventListener('click', () => this.send(null, { resume: true }, [], answer, 'resumed: choose a mode'));
    clear.addEventListener('click', async () => {
      const before = this.state && this.state.status && this.state.status.fault;
      const res = await this.send(null, { clear_fault: true }, [], answer, 'sent');
      if (!res) return;
      // What happened, from the state after the loop applied it: the fault may come back at
      // once (a sensor that still fails), and a fault latches a STOP that clearing keeps.
      let after = null;
      try { after = await getState(); } catch { /* the stream shows the connection state */ }
      const fault = after && after.status && after.status.fault;
      if (fault) {
        this.answer(answer, `the fault is still there: ${fault.reason}${before ? '' : ' (a new one)'}`, 'error');
      } else if (!before) {
        this.answer(answer, 'there was no fault to clear', 'ok');
      } else if (after && after.stopped) {
        this.answer(answer, `fault (${before.reason}) cleared; still stopped: Resume, then choose a mode`, 'ok');
      } else {
        this.answer(answer, `fault (${before.reason}) cleared`, 'ok');
      }
      if (after) this.observe(after);
    });
    // Esc is the emergency stop wherever the focus is: in a field, on a checkbox, in the
    // token dialog (which it also closes), held down or pressed again. Captured first, so no
    // other handler can swallow it.
    document.addEventListener('keydown', (e) => {
      if (e.key !== 'Escape' || e.repeat) return;
      this.stop(answer);
    }, { capture: true });
  }

  /** STOP: POST api/stop (never a token prompt in the way), latched until Resume. */
  async stop(answerEl) {
    this.answer(answerEl, 'stopping…', 'pending');
    const ticket = (answerEl.ticket = (answerEl.ticket || 0) + 1);
    try {
      const res = await stopNow();
      if (answerEl.ticket === ticket) this.answer(answerEl, res && res.applied ? 'stopped: mode off, 0 V' : 'stop sent; not yet acknowledged', 'ok');
      if (res && res.settings) this.sync(res.settings, res.seq);
    } catch (err) {
      if (answerEl.ticket === ticket) this.answer(answerEl, `STOP failed: ${err.message} (HTTP ${err.status}): use the hardware stop`, 'error');
    }
  }

  revert(input) {
    delete input.dataset.dirty;
    input.classList.remove('dirty');
    this.clearError(input);
    const answer = input.form && input.form.querySelector('.answer');
    if (answer && answer.dataset.kind === 'error') this.answer(answer, '', '');
    if (this.settings) this.syncInput(input, this.settings);
  }

  clearError(input) {
    input.removeAttribute('aria-invalid');
    const err = document.getElementById(input.getAttribute('aria-describedby'));
    if (err) err.textContent = '';
  }

  answer(el, text, kind) {
    if (!el) return;
    clearTimeout(el.clearTimer);
    el.textContent = text;
    el.dataset.kind = kind;
    if (kind === 'ok') el.clearTimer = setTimeout(() => { el.textContent = ''; }, ANSWER_CLEAR_MS);
  }

  /** Shows an error: beside the input the server's field names, else in the answer line. */
  showError(form, err, inputs, answerEl) {
    const field = (err.field || '').replace(/^\[\d+\]\.?/, '');
    const scope = form || this.root;
    const input = field && this.fieldInputs(scope).find((i) => i.dataset.field === field);
    if (input && input.type !== 'hidden') {
      input.setAttribute('aria-invalid', 'true');
      const el = document.getElementById(input.getAttribute('aria-describedby'));
      const now = this.settings && form && form.dataset.kind === 'command' ? getPath(this.settings, field) : undefined;
      if (el) { el.textContent = err.message + (now !== undefined ? ` (still ${show(now)})` : ''); el.dataset.kind = 'error'; }
      this.answer(answerEl, `not applied (HTTP ${err.status})`, 'error');
    } else {
      this.answer(answerEl, `not applied: ${err.message}${err.status ? ` (HTTP ${err.status})` : ''}`, 'error');
    }
    for (const i of inputs) if (i.type === 'checkbox' && this.settings) this.syncInput(i, this.settings);
  }

  async send(form, command, inputs, answerEl = form && form.querySelector('.answer'), okText = 'applied') {
    for (const i of inputs) this.clearError(i);
    this.answer(answerEl, 'sending…', 'pending');
    // An earlier command's answer (it waits for the loop) may arrive after this one's refusal:
    // only the newest request of an answer line may write it.
    const ticket = answerEl ? (answerEl.ticket = (answerEl.ticket || 0) + 1) : 0;
    const latest = () => !answerEl || answerEl.ticket === ticket;
    try {
      const res = await sendCommand(command);
      for (const i of inputs) { delete i.dataset.dirty; i.classList.remove('dirty'); this.checkInput(i); }
      if (latest()) this.answer(answerEl, `${okText}${res && res.seq !== undefined ? ` (#${res.seq})` : ''}`, 'ok');
      if (res && res.settings) this.sync(res.settings, res.seq);
      return res;
    } catch (err) {
      if (latest()) this.showError(form, err, inputs, answerEl);
      return null;
    }
  }

  async run(form, body, inputs) {
    const answerEl = form.querySelector('.answer');
    for (const i of inputs) this.clearError(i);
    this.answer(answerEl, 'starting…', 'pending');
    try {
      const run = await startRun(body);
      for (const i of inputs) this.checkInput(i);  // its warnings stay in view
      this.answer(answerEl, `run ${run.id} started (${run.kind}, ${run.samples_wanted} samples)`, 'ok');
      this.onRunStarted(run);
    } catch (err) {
      this.showError(form, err, inputs, answerEl);
    }
  }

  syncInput(input, settings) {
    const v = getPath(settings, input.dataset.field);
    if (v === undefined) return;
    if (input.type === 'checkbox') input.checked = Boolean(v);
    else if (input.value !== show(v)) input.value = show(v);
  }

  /**
   * The server's whole state (each status event): kept for what the answers say, and the run
   * buttons are disabled while a run is pending or recording (one run at a time).
   */
  observe(state) {
    this.state = state;
    const run = state && state.run;
    const busy = Boolean(run && (run.state === 'pending' || run.state === 'recording'));
    for (const form of this.root.querySelectorAll('form.cmd[data-kind="run"]')) {
      const button = form.querySelector('button[type="submit"]');
      if (!button) continue;
      button.disabled = busy;
      button.title = busy ? `run ${run.id} is ${run.state}: one run at a time` : '';
    }
  }

  /** A new server (or a restart): its command numbers start again. */
  resetSeq() { this.seq = -1; }

  /**
   * Writes the server's settings into every command input the user is not editing. `seq`
   * (the server's applied_seq) keeps an answer that left before a newer one from winning.
   */
  sync(settings, seq) {
    if (!settings) return;
    if (Number.isFinite(seq)) {
      if (seq < this.seq) return;
      this.seq = seq;
    }
    this.settings = settings;
    this.showRanges();
    for (const form of this.root.querySelectorAll('form.cmd[data-kind="command"]')) {
      for (const input of this.fieldInputs(form)) {
        if (input.dataset.dirty || input.dataset.pending) continue;
        this.syncInput(input, settings);
      }
      for (const group of form.querySelectorAll('.seg[data-field]')) {
        const v = getPath(settings, group.dataset.field);
        for (const b of group.querySelectorAll('button')) b.setAttribute('aria-pressed', String(b.value === v));
      }
    }
  }
}
