// What every input means and accepts: help text, the server's range (shown before sending),
// and warnings for values that are legal but suspicious. The server checks again and its
// answer is final; this only saves a round trip and says it in plain words.
//
// range: [lo, hi, loClosed, hiClosed], or a function of the server's settings returning one.

const PI_OVER_TS = (s) => [0.1, Math.PI / (s && s.sample_time > 0 ? s.sample_time : 0.05), true, false];
// The soft position limits: a setpoint beyond them would be a fault on arrival.
const POSITION = (s) => (s && s.safety ? [s.safety.position_min, s.safety.position_max, true, true] : null);

export const FIELDS = {
  setpoint: {
    name: 'r', unit: 'rad', range: POSITION,
    help: 'Setpoint: the position the controller drives the motor to, in radians.',
  },
  'prbs.amplitude': {
    name: 'PRBS amplitude', unit: 'V', range: [0, 1000, true, true],
    help: 'The PRBS adds ± this many volts to the control to excite the motor for identification. '
      + 'Larger: faster, surer identification, more motion. 0.1-1 V suits the simulator.',
    warn: (v, s) => (s && v > s.voltage_limit ? `above the voltage limit (${s.voltage_limit} V): the output saturates and the excitation is cut` : null),
  },
  'estimator.lambda': {
    name: 'λ', range: [0, 1, false, true],
    help: 'Forgetting factor of the recursive least squares, in (0, 1]: 1 remembers everything; '
      + '0.95 forgets with a memory of about 1 / (1 - λ) = 20 samples, and tracks a changing motor.',
    warn: (v) => (v < 0.8 ? 'a memory of under 5 samples: the estimates will be noisy' : null),
  },
  'pd.kp': {
    name: 'Kp', unit: 'V/rad', range: (s) => (s && s.supervisor && s.supervisor.gain_sign < 0 ? [-1e4, 0, true, true] : [0, 1e4, true, true]),
    help: 'Proportional gain of the fixed PD controller, volts per radian of error; its sign is the rig\'s gain sign '
      + '(supervisor.gain_sign): the other would push the motor away from the setpoint.',
  },
  'pd.kd': {
    name: 'Kd', unit: 'V·s/rad', range: (s) => (s && s.supervisor && s.supervisor.gain_sign < 0 ? [-1e4, 0, true, true] : [0, 1e4, true, true]),
    help: 'Derivative gain of the fixed PD controller, volts per radian per second; of the rig\'s gain sign, as Kp.',
  },
  'pd.alpha': {
    name: 'α', range: [0, 1, true, false],
    help: 'Filter pole of the PD derivative, in [0, 1): 0 is no filter; closer to 1 smooths more, with more lag.',
  },
  'pole_placement.zeta': {
    name: 'ζ', range: [0.1, 10, true, true],
    help: 'Damping ratio of the desired closed-loop pole pair: 1 is critically damped (no overshoot); '
      + '0.7 overshoots about 5 %.',
    warn: (v) => (v < 0.4 ? `a lightly damped design: about ${Math.round(100 * Math.exp(-Math.PI * v / Math.sqrt(1 - v * v)))} % overshoot` : null),
  },
  'pole_placement.wn': {
    name: 'ωn', unit: 'rad/s', range: PI_OVER_TS,
    help: 'Natural frequency of the desired closed-loop poles, rad/s: higher is faster and asks for more voltage. '
      + 'Below the Nyquist rate π / Ts.',
    warn: (v, s) => (s && v * s.sample_time > 0.5 ? 'fast for this sample time: expect large gains and saturation' : null),
  },
  to: {
    name: 'step target', unit: 'rad', range: POSITION,
    help: 'The setpoint the step run steps to; the run records from the step for its duration.',
  },
  duration: {
    name: 'duration', unit: 's', range: [0, 3600, false, true],
    help: 'How long the run records, in seconds (at most an hour).',
  },
  amplitude: {
    name: 'PRBS amplitude', unit: 'V', range: [0, 1000, true, true],
    help: 'The PRBS amplitude for this run, volts; the PRBS is switched off at its end.',
    warn: (v, s) => (s && v > s.voltage_limit ? `above the voltage limit (${s.voltage_limit} V): the output saturates` : null),
  },
};

/** Help for controls that are not number inputs, by element id. */
export const HELP = {
  'in-prbs-enabled': 'Adds the pseudo-random binary sequence to the control: the excitation identification needs.',
  'in-ident': 'Runs the recursive estimator of the motor model (a1, a2, b1, b2) every sample.',
  'reset-estimator': 'Forgets the estimates and starts identification again from θ0 with a large P.',
  'in-method': 'ERLS: exponentially weighted least squares. IV: instrumental variables, without the bias sensor noise gives least squares.',
  'in-mode': 'off: 0 V. PD: the fixed PD. adaptive: pole placement from the estimates. auto: PD until the estimates converge, then adaptive, back to the PD if the model proves wrong.',
  'in-form': 'paper: the paper\'s PID on the error. 2dof: the setpoint enters without the controller\'s zeros (less overshoot on steps).',
  'commission-run': 'A small voltage ramp each way in mode off: checks the sign and size of the response.',
};

const trim = (v) => String(Number(v.toPrecision(6)) + 0);  // + 0: -0 reads 0

/** The range as words: "from 0 to 1", "above 0, up to 1". */
export function rangeText(range) {
  const [lo, hi, loC, hiC] = range;
  if (loC && hiC) return `from ${trim(lo)} to ${trim(hi)}`;
  if (!loC && hiC) return `above ${trim(lo)}, up to ${trim(hi)}`;
  if (loC && !hiC) return `from ${trim(lo)} to below ${trim(hi)}`;
  return `between ${trim(lo)} and ${trim(hi)}, both excluded`;
}

/** A plain decimal number: digits, one point, an exponent. Nothing else is read as one. */
const NUMBER = /^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$/;

/**
 * Checks an input's text: {error} (do not send), {warning} (send, but say why it is odd), or {}.
 * The fields are text, read here strictly: a number field would drop what it does not take
 * ("1,5" became 15, "1 000" 1000) and send that without a word.
 */
export function check(field, { text }, settings) {
  const info = FIELDS[field];
  if (!info) return {};
  const label = info.name;
  const t = text.trim();
  if (t === '') return { error: `${label}: enter a value` };
  if (/^[+-]?\d+,\d+$/.test(t)) return { error: `${label}: a decimal point, not a comma (${t.replace(',', '.')})` };
  if (!NUMBER.test(t)) return { error: `${label}: not a number` };
  const v = Number(t);
  if (!Number.isFinite(v)) return { error: `${label}: out of range for a number` };
  const range = typeof info.range === 'function' ? info.range(settings) : info.range;
  if (range && (v < range[0] || v > range[1] || (!range[2] && v === range[0]) || (!range[3] && v === range[1]))) {
    return { error: `${label} must be ${rangeText(range)}${info.unit ? ` ${info.unit}` : ''}` };
  }
  const warning = info.warn ? info.warn(v, settings) : null;
  return warning ? { warning: `${label}: ${warning}` } : {};
}

/** The range hint shown beside an input, or ''. */
export function hint(field, settings) {
  const info = FIELDS[field];
  if (!info || !info.range) return '';
  const range = typeof info.range === 'function' ? info.range(settings) : info.range;
  if (!range) return '';
  return `${rangeText(range)}${info.unit ? ` ${info.unit}` : ''}`;
}
