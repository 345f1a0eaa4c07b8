// Presets: named sets of the tuner's settings (zeta, wn, form, lambda, estimator, PD gains)
// kept on the server, so every browser sees the same ones; applied in one click as a command.

import { deletePreset, getPresets, putPreset, sendCommand } from './api.js';
import { fmt } from './plots.js';

/** The tuner's settings out of the server's settings: what a preset saves. */
export function tunerSettings(s) {
  return {
    pole_placement: { zeta: s.pole_placement.zeta, wn: s.pole_placement.wn, form: s.pole_placement.form,
      observer_pole: s.pole_placement.observer_pole },
    estimator: { lambda: s.estimator.lambda, method: s.estimator.method },
    pd: { kp: s.pd.kp, kd: s.pd.kd, alpha: s.pd.alpha },
  };
}

/** One line for a preset's settings: "ζ 1, ωn 1.5 rad/s, 2dof, λ 0.98". */
function describe(settings) {
  const p = settings.pole_placement || {}, e = settings.estimator || {}, d = settings.pd || {};
  const parts = [];
  if (p.zeta !== undefined) parts.push(`ζ ${fmt(p.zeta)}`);
  if (p.wn !== undefined) parts.push(`ωn ${fmt(p.wn, 'rad/s')}`);
  if (p.form) parts.push(p.form);
  if (p.observer_pole) parts.push(`observer ${fmt(p.observer_pole)}`);
  if (e.lambda !== undefined) parts.push(`λ ${fmt(e.lambda)}`);
  if (e.method) parts.push(e.method);
  if (d.kp !== undefined || d.kd !== undefined) parts.push(`PD ${fmt(d.kp)} / ${fmt(d.kd)}${d.alpha !== undefined ? ` / ${fmt(d.alpha)}` : ''}`);
  return parts.join(', ');
}

export class Presets {
  /** root: the presets card; settings(): the server's settings now; onApplied(res): after a preset was applied. */
  constructor(root, { settings, onApplied = () => {} }) {
    this.root = root;
    this.settings = settings;
    this.onApplied = onApplied;
    this.list = root.querySelector('ul');
    this.answer = root.querySelector('.answer');
    root.querySelector('form').addEventListener('submit', (e) => { e.preventDefault(); this.save(); });
  }

  say(text, kind) { this.answer.textContent = text; this.answer.dataset.kind = kind; }

  async refresh() {
    let data;
    try { data = await getPresets(); } catch (e) { this.say(`presets: ${e.message}`, 'error'); return; }
    this.render(data.presets || []);
    if (data.error) this.say(data.error, 'error');
  }

  render(presets) {
    this.list.replaceChildren();
    if (!presets.length) {
      const li = document.createElement('li');
      li.className = 'small';
      li.textContent = 'none yet: save the current settings under a name';
      this.list.appendChild(li);
    }
    for (const p of presets) {
      const li = document.createElement('li');
      li.dataset.preset = p.name;
      const apply = document.createElement('button');
      apply.type = 'button';
      apply.textContent = p.name;
      apply.title = `apply: ${describe(p.settings)}`;
      apply.addEventListener('click', () => this.apply(p));
      const text = document.createElement('span');
      text.className = 'small';
      text.textContent = describe(p.settings);
      const remove = document.createElement('button');
      remove.type = 'button';
      remove.className = 'secondary small-button';
      remove.textContent = 'delete';
      remove.setAttribute('aria-label', `delete the preset ${p.name}`);
      remove.addEventListener('click', () => this.remove(p.name));
      li.append(apply, ' ', text, ' ', remove);
      this.list.appendChild(li);
    }
  }

  async apply(preset) {
    this.say(`applying ${preset.name}…`, 'pending');
    try {
      const res = await sendCommand(preset.settings);
      this.say(`${preset.name} applied (#${res.seq})`, 'ok');
      this.onApplied(res);
    } catch (e) {
      this.say(`${preset.name} not applied: ${e.message}`, 'error');
    }
  }

  async save() {
    const input = this.root.querySelector('input');
    const name = input.value.trim();
    const settings = this.settings();
    if (!name) return this.say('give the preset a name', 'error');
    if (!settings) return this.say('no settings from the server yet', 'error');
    try {
      await putPreset(name, tunerSettings(settings));
      input.value = '';
      this.say(`saved ${name}`, 'ok');
      await this.refresh();
    } catch (e) {
      this.say(`not saved: ${e.message}`, 'error');
    }
  }

  async remove(name) {
    try {
      await deletePreset(name);
      this.say(`deleted ${name}`, 'ok');
    } catch (e) {
      this.say(`not deleted: ${e.message}`, 'error');
    }
    await this.refresh();
  }
}
