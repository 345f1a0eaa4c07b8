// Sample history: a bounded ring of the streamed columns, whatever the loop rate.
//
// Two levels of at most CAPACITY points per column: `raw` keeps the newest samples as they
// came (10 minutes at 20 Hz, 12 s at 1 kHz) and `coarse` keeps min and max of every BUCKET_S
// of loop time (10 minutes at any rate). view() joins them and thins the result to a bounded
// number of points by min/max per time bucket, so a plot never draws more than it can show.

export const CAPACITY = 12000;
export const BUCKET_S = 0.1;

class Ring {
  constructor(names, capacity) {
    this.names = names;
    this.capacity = capacity;
    this.cols = Object.fromEntries(names.map((n) => [n, new Float64Array(capacity)]));
    this.head = 0;   // next write position
    this.size = 0;
  }

  push(get) {
    for (const n of this.names) this.cols[n][this.head] = get(n);
    this.head = (this.head + 1) % this.capacity;
    if (this.size < this.capacity) this.size++;
  }

  /** Physical position of the i-th oldest point. */
  pos(i) { return (this.head - this.size + i + this.capacity) % this.capacity; }

  at(name, i) { return this.cols[name][this.pos(i)]; }

  /** Number of points with t < x (the column "t" is increasing). */
  lowerBound(x) {
    let lo = 0, hi = this.size;
    const t = this.cols.t;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (t[this.pos(mid)] < x) lo = mid + 1; else hi = mid;
    }
    return lo;
  }

  /** Points with lo <= t < hi into out (arrays by name). */
  collect(names, t0, t1, out) {
    const a = this.lowerBound(t0), b = this.lowerBound(t1);
    for (let i = a; i < b; i++) {
      const p = this.pos(i);
      for (let k = 0; k < names.length; k++) out[k].push(this.cols[names[k]][p]);
    }
  }
}

/** The numeric columns of a batch, in a stable order ("t" first). */
export function batchColumns(batch) {
  const skip = new Set(['n0', 'count', 'mode', 'active', 'health']);
  return Object.keys(batch).filter((k) => !skip.has(k) && Array.isArray(batch[k])).sort((a, b) =>
    (a === 't' ? -1 : b === 't' ? 1 : a < b ? -1 : a > b ? 1 : 0));
}

export class History {
  constructor() { this.reset([]); }

  reset(names) {
    this.names = names;
    this.raw = new Ring(names, CAPACITY);
    this.coarse = new Ring(names, CAPACITY + 400);
    this.bucket = null;
    this.nextN = null;
    this.generation = (this.generation || 0) + 1;
    this.total = 0;
  }

  /**
   * Appends one batch. Returns "reset" when the history had to start again (another loop:
   * the server restarted, or the columns changed), otherwise "appended".
   */
  append(batch) {
    const names = batchColumns(batch);
    let result = 'appended';
    const sameColumns = names.length === this.names.length && names.every((n, i) => n === this.names[i]);
    const lastT = this.raw.size ? this.raw.at('t', this.raw.size - 1) : -Infinity;
    // Another server (a restart: its times may overlap the old one's), or time going back.
    const otherServer = batch.server !== undefined && this.server !== undefined && batch.server !== this.server;
    if (!sameColumns || otherServer || (this.nextN !== null && batch.n0 < this.nextN) || !(batch.t[0] > lastT)) {
      this.reset(names);
      result = 'reset';
    }
    const count = batch.t.length;
    for (let i = 0; i < count; i++) {
      const get = (n) => { const v = batch[n][i]; return v === null || v === undefined ? NaN : v; };
      this.raw.push(get);
      this.addToBucket(get);
    }
    this.nextN = batch.n0 + count;
    this.server = batch.server;
    this.total += count;
    return result;
  }

  addToBucket(get) {
    const t = get('t');
    let b = this.bucket;
    if (b && t >= b.start + BUCKET_S) { this.flushBucket(); b = null; }
    if (!b) {
      b = this.bucket = { start: Math.floor(t / BUCKET_S) * BUCKET_S, t0: t, t1: t, n: 0, first: {}, min: {}, max: {}, minAt: {}, maxAt: {} };
    }
    for (const n of this.names) {
      const v = get(n);
      if (b.n === 0) { b.first[n] = v; b.min[n] = v; b.max[n] = v; b.minAt[n] = 0; b.maxAt[n] = 0; continue; }
      if (v < b.min[n]) { b.min[n] = v; b.minAt[n] = b.n; }
      if (v > b.max[n]) { b.max[n] = v; b.maxAt[n] = b.n; }
    }
    b.t1 = t;
    b.n++;
  }

  flushBucket() {
    const b = this.bucket;
    this.bucket = null;
    if (!b) return;
    if (b.n === 1) { this.coarse.push((n) => (n === 't' ? b.t0 : b.first[n])); return; }
    // Two points: the extreme that came first at t0, the other at t1.
    const firstOf = (n) => (b.minAt[n] <= b.maxAt[n] ? b.min[n] : b.max[n]);
    const secondOf = (n) => (b.minAt[n] <= b.maxAt[n] ? b.max[n] : b.min[n]);
    this.coarse.push((n) => (n === 't' ? b.t0 : firstOf(n)));
    this.coarse.push((n) => (n === 't' ? b.t1 : secondOf(n)));
  }

  get size() { return this.raw.size; }
  has(name) { return this.names.includes(name); }

  /** The newest value of a column, or NaN. */
  latest(name) {
    if (!this.raw.size || !this.has(name)) return NaN;
    return this.raw.at(name, this.raw.size - 1);
  }

  /** Loop time of the oldest point kept (raw or coarse), or NaN. */
  oldestTime() {
    if (this.coarse.size) return Math.min(this.coarse.at('t', 0), this.raw.at('t', 0));
    return this.raw.size ? this.raw.at('t', 0) : NaN;
  }

  /**
   * Columns `names` (without "t") for t0 <= t <= t1 as [t, ...names] arrays, at most
   * about maxPoints long: the coarse level where the raw ring no longer reaches, then raw.
   */
  view(names, t0, t1, maxPoints) {
    const all = ['t', ...names];
    const out = all.map(() => []);
    if (!this.raw.size) return out;
    const rawStart = this.raw.at('t', 0);
    const wrapped = this.total > this.raw.size;
    if (wrapped && t0 < rawStart && this.coarse.size) this.coarse.collect(all, t0, Math.min(rawStart, t1), out);
    this.raw.collect(all, Math.max(t0, wrapped ? rawStart : -Infinity), t1 + 1e-9, out);
    const result = out[0].length > maxPoints ? thin(out, t0, t1, maxPoints) : out;
    for (let c = 1; c < result.length; c++) {
      const col = result[c];
      for (let i = 0; i < col.length; i++) if (Number.isNaN(col[i])) col[i] = null;  // a gap for uPlot
    }
    return result;
  }
}

/** Min/max per time bucket: at most two points per bucket, in the order they came. */
export function thin(cols, t0, t1, maxPoints) {
  const buckets = Math.max(1, Math.floor(maxPoints / 2));
  const width = (t1 - t0) / buckets || 1;
  const t = cols[0];
  const out = cols.map(() => []);
  let i = 0;
  while (i < t.length) {
    const k = Math.floor((t[i] - t0) / width);
    let j = i;
    while (j < t.length && Math.floor((t[j] - t0) / width) === k) j++;
    if (j - i <= 2) {
      for (let p = i; p < j; p++) for (let c = 0; c < cols.length; c++) out[c].push(cols[c][p]);
    } else {
      out[0].push(t[i], t[j - 1]);
      for (let c = 1; c < cols.length; c++) {
        const col = cols[c];
        let lo = i, hi = i;
        for (let p = i + 1; p < j; p++) {
          if (col[p] < col[lo]) lo = p;
          if (col[p] > col[hi]) hi = p;
        }
        if (lo <= hi) out[c].push(col[lo], col[hi]); else out[c].push(col[hi], col[lo]);
      }
    }
    i = j;
  }
  return out;
}
