// The live plots: uPlot charts over the sample history, redrawn at most once per frame.
//
// A plot window is either live (the newest `span` seconds, scrolling) or fixed (paused, or
// zoomed by dragging on a plot); double-click or Resume goes back to live. The time axis never
// starts before the oldest sample kept. A live window is redrawn when the newest sample has
// moved by a pixel column or more: every frame at 10 s, about twice a second at 10 minutes,
// where redrawing at every batch would only repaint the same pixels. Every drawn batch
// records its display latency: Date.now() minus the wall_ms of the newest sample drawn.

/* global uPlot */

const COLORS = {
  r: '#7a7a7a', y: '#1565c0', u: '#c62828', prbs: '#ef6c00', e: '#6a1b9a',
  a1: '#1565c0', a2: '#2e7d32', a3: '#6d4c41', b1: '#c62828', b2: '#6a1b9a', b3: '#00838f',
  beta0: '#1565c0', beta1: '#2e7d32', beta2: '#c62828', beta3: '#6d4c41', alpha: '#ef6c00', alpha2: '#ad1457',
};
const HEIGHT = 170;

/** y range with a margin; a flat line gets a band around it instead of uPlot's 0..100. */
function yRange(u, min, max) {
  if (min === null || max === null || !Number.isFinite(min) || !Number.isFinite(max)) return [-1, 1];
  if (max - min < 1e-12 * Math.max(1, Math.abs(min))) {
    const d = Math.abs(min) * 0.1 || 1;
    return [min - d, max + d];
  }
  const pad = (max - min) * 0.08;
  return [min - pad, max + pad];
}
const LATENCY_KEEP = 2000;

/** Below this a displayed value is rounding noise (3.6e-15 V after a subtraction): shown as 0. */
const NOISE = 1e-12;

/** Number with about five significant digits and a unit; rounding noise and -0 as 0. */
export function fmt(v, unit = '', digits = 5) {
  if (v === null || v === undefined || Number.isNaN(v)) return '–';
  if (!Number.isFinite(v)) return String(v);
  const a = Math.abs(v);
  let s;
  if (a < NOISE) s = '0';
  else if (a < 1e-4 || a >= 1e6) s = v.toExponential(digits - 1).replace(/\.?0+e/, 'e');
  else s = String(Number(v.toPrecision(digits)));
  return unit ? `${s} ${unit}` : s;
}

/**
 * Axis tick labels with as many decimals as the tick step needs, so neighbours never read the
 * same ("0, 0, -0" on a ±3e-4 axis); exponents for steps below 1e-3 or above 1e5.
 */
export function tickLabels(u, splits) {
  if (splits.length < 2) return splits.map((v) => fmt(v));
  const step = Math.abs(splits[1] - splits[0]) || Math.abs(splits[0]) || 1;
  if (step < 1e-3 || step >= 1e5) {
    const exp = Math.floor(Math.log10(step));
    const mantissaDigits = Math.max(1, Math.floor(Math.log10(Math.max(...splits.map((v) => Math.abs(v)))) - exp) + 1);
    return splits.map((v) => (Math.abs(v) < step * 1e-6 ? '0' : v.toExponential(Math.min(6, mantissaDigits - 1)).replace(/\.?0+e/, 'e')));
  }
  // The fewest decimals that write the step exactly: 0.25 needs two, 0.5 one, 2 none.
  let decimals = 0;
  while (decimals < 12 && Math.abs(step * 10 ** decimals - Math.round(step * 10 ** decimals)) > 1e-6 * step * 10 ** decimals) decimals++;
  return splits.map((v) => {
    const s = v.toFixed(decimals);
    return /^-0(\.0*)?$/.test(s) ? s.slice(1) : s;
  });
}

/** The plot definitions for the columns the stream sends (order 2 or 3). */
function definitions(columns, trueParams) {
  const has = (c) => columns.includes(c);
  const pick = (list) => list.filter(has);
  const order = has('a3') ? 3 : 2;
  const aCols = pick(['a1', 'a2', 'a3']).slice(0, order);
  const bCols = pick(['b1', 'b2', 'b3']).slice(0, order);
  const truth = (c) => (trueParams && typeof trueParams[c] === 'number' ? trueParams[c] : null);
  const trueSeries = (cols, scale) => cols.filter((c) => truth(c) !== null).map((c) => ({
    label: `${c} true`, constant: c, scale, unit: '', stroke: COLORS[c], dash: [6, 4], width: 1.25,
  }));
  return [
    { id: 'position', unit: 'rad', series: [
      { col: 'r', label: 'r setpoint', unit: 'rad', stepped: true, width: 1.5, dash: [2, 3] },
      { col: 'y', label: 'y position', unit: 'rad', width: 2 },
    ] },
    { id: 'control', unit: 'V', series: [
      { col: 'u', label: 'u applied', unit: 'V', width: 1.5 },
      { col: 'prbs', label: 'PRBS part', unit: 'V', width: 1, stepped: true },
    ] },
    // a and b in plots of their own: on two auto-scaled axes of one plot, a2 (0.8) and b1
    // (0.045) fall on the same pixels and four estimates look like two.
    { id: 'estimates', scales: [{ key: 'a', label: 'a' }], series: [
      ...aCols.map((c) => ({ col: c, label: c, scale: 'a', width: 1.75 })),
      ...trueSeries(aCols, 'a'),
    ] },
    { id: 'estimates-b', scales: [{ key: 'b', label: 'b' }], series: [
      ...bCols.map((c) => ({ col: c, label: c, scale: 'b', width: 1.75 })),
      ...trueSeries(bCols, 'b'),
    ] },
    { id: 'error', unit: 'rad', series: [{ col: 'e', label: 'e', unit: 'rad', width: 1.25 }] },
    { id: 'controller', robust: true, scales: [{ key: 'beta', label: 'V/rad' }, { key: 'alpha', label: 'alpha', side: 1 }], series: [
      ...pick(['beta0', 'beta1', 'beta2', 'beta3']).map((c) => ({ col: c, label: c.replace('beta', 'β'), unit: 'V/rad', scale: 'beta', width: 1.5 })),
      ...pick(['alpha', 'alpha2']).map((c) => ({ col: c, label: c.replace('alpha', 'α'), scale: 'alpha', width: 1.5 })),
    ] },
  ];
}

/**
 * A range that leaves out short spikes: the interquartile band of the values widened three
 * times on each side (and never past the data). A redesign from a half-identified model can
 * ask for 1e6 V/rad for a few samples; drawn to scale, it would flatten everything else.
 */
function robustRange(u, key, min, max) {
  const r = u.robust && u.robust[key];
  return r ? yRange(u, Math.max(min, r[0]), Math.min(max, r[1])) : yRange(u, min, max);
}

function robustBand(values) {
  if (values.length < 8) return null;
  values.sort((a, b) => a - b);
  const q = (p) => values[Math.floor(p * (values.length - 1))];
  const q1 = q(0.25), q3 = q(0.75), iqr = q3 - q1;
  const pad = Math.max(3 * iqr, 0.05 * Math.max(Math.abs(q1), Math.abs(q3)), 1e-9);
  return [q1 - pad, q3 + pad];
}

export class Plots {
  /** history: the History; root: element holding figure#plot-<id> > .plot-body. */
  constructor(history, root) {
    this.history = history;
    this.liveHistory = history;
    this.root = root;
    this.span = 30;
    this.mode = 'live';          // 'live' | 'paused' | 'zoomed'
    this.range = [0, 1];         // the x range of a fixed window
    this.x = [0, 1];             // the x range drawn
    this.plots = {};
    this.defs = [];
    this.signature = '';
    this.frame = 0;
    this.dirtyFixed = true;      // a fixed window must be redrawn once
    this.lastDrawnTotal = -1;
    this.lastDrawnT = NaN;       // the newest sample time of the last live draw
    this.latencies = [];
    this.draws = 0;
    this.firstDrawAt = NaN;      // performance.now() of the first frame with samples
    this.onChange = () => {};    // view state changed (live, paused, zoomed)
    this.onDraw = () => {};      // after each drawn frame
    new ResizeObserver(() => this.resize()).observe(root);
  }

  /** Builds the plots for these columns and true values (again only when they change). */
  configure(columns, trueParams) {
    if (this.history === this.liveHistory) this.trueParamsLive = trueParams;
    else trueParams = null;  // a log's motor is not the simulator's now
    const defs = definitions(columns, trueParams);
    const signature = JSON.stringify(defs.map((d) => d.series.map((s) => s.col || s.label)));
    this.trueParams = trueParams;
    this.dirtyFixed = true;
    if (signature === this.signature) return;
    this.signature = signature;
    for (const u of Object.values(this.plots)) u.destroy();
    this.plots = {};
    this.defs = defs;
    for (const def of defs) this.plots[def.id] = this.create(def);
    this.requestDraw();
  }

  create(def) {
    const body = this.root.querySelector(`#plot-${def.id} .plot-body`);
    const scales = { x: { time: false, auto: false, range: () => this.x } };
    const axes = [{ label: 't (s)', labelSize: 14, size: 36 }];
    if (def.scales) {
      for (const s of def.scales) {
        scales[s.key] = { auto: true, range: def.robust ? (u, min, max) => robustRange(u, s.key, min, max) : yRange };
        axes.push({ scale: s.key, label: s.label, labelSize: 16, size: 62, side: s.side === 1 ? 1 : 3, grid: { show: s.side !== 1 }, values: tickLabels });
      }
    } else {
      scales.v = { auto: true, range: yRange };
      axes.push({ scale: 'v', label: def.unit, labelSize: 16, size: 62, values: tickLabels });
    }
    const series = [{ label: 't', value: (u, v) => fmt(v, 's', 6) }];
    for (const s of def.series) {
      series.push({
        label: s.label,
        scale: s.scale || 'v',
        stroke: COLORS[s.col || s.constant] || '#333',
        width: s.width || 1.5,
        dash: s.dash,
        paths: s.stepped ? uPlot.paths.stepped({ align: 1 }) : undefined,
        points: { show: false },
        value: (u, v) => fmt(v, s.unit),
        spanGaps: false,
      });
    }
    const opts = {
      width: Math.max(200, body.clientWidth), height: HEIGHT,
      scales, axes, series,
      legend: { live: true },
      cursor: {
        sync: { key: 'selftune' },
        drag: { x: true, y: false, setScale: false },
        bind: { dblclick: () => () => { this.resume(); return null; } },
      },
      hooks: { setSelect: [(u) => this.selected(u)] },
    };
    const u = new uPlot(opts, [[], ...def.series.map(() => [])], body);
    u.def = def;
    return u;
  }

  selected(u) {
    const { left, width } = u.select;
    if (width > 3) {
      // Only where there are samples: a drag over the empty part zooms onto nothing.
      const oldest = this.history.oldestTime(), newest = this.history.latest('t');
      const a = Math.max(u.posToVal(left, 'x'), oldest), b = Math.min(u.posToVal(left + width, 'x'), newest);
      if (b > a) this.zoom(a, b);
    }
    u.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
  }

  resize() {
    for (const u of Object.values(this.plots)) {
      const body = this.root.querySelector(`#plot-${u.def.id} .plot-body`);
      const width = Math.max(200, body.clientWidth);
      if (width !== u.width) u.setSize({ width, height: HEIGHT });
    }
    this.dirtyFixed = true;
    this.requestDraw();
  }

  setSpan(seconds) {
    this.span = seconds;
    this.resume();
  }

  pause() {
    if (this.mode !== 'live') return;
    this.mode = 'paused';
    this.range = this.x.slice();
    this.dirtyFixed = true;
    this.onChange(this.mode);
  }

  resume() {
    if (this.history !== this.liveHistory) {
      // A log has no live end: back to the whole of it (the viewer's banner goes back to live).
      this.mode = 'zoomed';
      this.range = [this.history.oldestTime(), this.history.latest('t')];
      this.dirtyFixed = true;
      this.onChange(this.mode);
      this.requestDraw();
      return;
    }
    this.mode = 'live';
    this.dirtyFixed = true;  // the live window's first frame is drawn whatever moved
    this.onChange(this.mode);
    this.requestDraw();
  }

  zoom(a, b) {
    if (!(b > a)) return;
    this.mode = 'zoomed';
    this.range = [a, b];
    this.dirtyFixed = true;
    this.onChange(this.mode);
    this.requestDraw();
  }

  /**
   * Draws another history (a log in the viewer) or the live one again. A log is shown whole
   * and paused; the live history goes back to live.
   */
  showHistory(history) {
    const log = history !== this.liveHistory;
    this.history = history;
    this.lastDrawnTotal = -1;
    this.lastDrawnT = NaN;
    this.signature = '';  // its columns may differ: build the plots again
    this.configure(history.names, log ? null : this.trueParamsLive);
    if (log) {
      this.mode = 'zoomed';
      this.range = [history.oldestTime(), history.latest('t')];
      this.dirtyFixed = true;
      this.onChange(this.mode);
      this.requestDraw();
    } else {
      this.resume();
    }
  }

  /** Clears a fixed window when the history started again (a new server). */
  historyReset() {
    this.lastDrawnTotal = -1;
    this.lastDrawnT = NaN;
    if (this.mode !== 'live') this.resume();
    this.requestDraw();
  }

  /** The same server's history came again (a reconnect): redraw whatever the view. */
  dataReplaced() {
    this.lastDrawnTotal = -1;
    this.lastDrawnT = NaN;
    this.dirtyFixed = true;
    this.requestDraw();
  }

  /** Seconds per pixel column of the narrowest plot in a live window. */
  pixelSeconds() {
    let width = Infinity;
    for (const u of Object.values(this.plots)) width = Math.min(width, u.width);
    return Number.isFinite(width) && width > 0 ? this.span / width : 0;
  }

  requestDraw() {
    if (!this.frame) this.frame = requestAnimationFrame(() => this.draw());
  }

  draw() {
    this.frame = 0;
    const h = this.history;
    if (!h.size || !this.defs.length) { this.onDraw(); return; }
    const live = this.mode === 'live';
    if (!live && !this.dirtyFixed) { this.onDraw(); return; }
    if (live && h.total === this.lastDrawnTotal && !this.dirtyFixed) { this.onDraw(); return; }
    const tEnd = h.latest('t');
    // Less than a pixel column newer than what is drawn: the same picture. The next batch asks again.
    if (live && !this.dirtyFixed && tEnd - this.lastDrawnT < this.pixelSeconds()) { this.onDraw(); return; }
    this.x = live ? [Math.max(tEnd - this.span, h.oldestTime()), tEnd] : this.range.slice();
    if (!(this.x[1] > this.x[0])) this.x[1] = this.x[0] + 1e-3;
    for (const def of this.defs) {
      const u = this.plots[def.id];
      const cols = def.series.filter((s) => s.col).map((s) => s.col);
      const maxPoints = Math.max(400, 2 * u.width);
      const view = h.view(cols, this.x[0], this.x[1], maxPoints);
      const n = view[0].length;
      const data = [view[0]];
      let k = 1;
      for (const s of def.series) {
        if (s.col) data.push(view[k++]);
        else {
          const v = this.trueParams ? this.trueParams[s.constant] : null;
          data.push(new Array(n).fill(typeof v === 'number' ? v : null));
        }
      }
      if (def.robust) {
        u.robust = {};
        let clipped = false;
        for (const key of def.scales.map((x) => x.key)) {
          const values = [];
          def.series.forEach((sd, i) => {
            if (sd.scale !== key) return;
            for (const v of data[i + 1]) if (v !== null && Number.isFinite(v)) values.push(v);
          });
          const band = robustBand(values.slice());
          u.robust[key] = band;
          if (band && values.some((v) => v < band[0] || v > band[1])) clipped = true;
        }
        u.root.closest('figure').dataset.clipped = String(clipped);
      }
      u.setData(data);
      // Without a cursor on the plots the legend shows the newest values.
      if (n && !(u.cursor.left >= 0)) u.setLegend({ idx: n - 1 }, false);
      const fig = u.root.closest('figure');
      fig.dataset.points = String(n);
      fig.dataset.tLast = n ? String(view[0][n - 1]) : '';
    }
    this.dirtyFixed = false;
    this.draws++;
    if (Number.isNaN(this.firstDrawAt)) this.firstDrawAt = performance.now();
    if (live) this.lastDrawnT = tEnd;
    if (live && h.total !== this.lastDrawnTotal) {
      this.lastDrawnTotal = h.total;
      const wall = h.latest('wall_ms');
      if (Number.isFinite(wall)) {
        this.latencies.push(Date.now() - wall);
        if (this.latencies.length > LATENCY_KEEP) this.latencies.splice(0, this.latencies.length - LATENCY_KEEP);
      }
    }
    this.onDraw();
  }

  /** Display latency quantile q (0..1) over the recorded draws, in ms. */
  latencyQuantile(q) {
    if (!this.latencies.length) return NaN;
    const s = this.latencies.slice().sort((a, b) => a - b);
    return s[Math.min(s.length - 1, Math.floor(q * s.length))];
  }
}
