// Sample history: a bounded ring of the streamed columns, whatever the loop rate.
//
// Two levels of at most CAPACITY points per column: `raw` keeps the newest samples as they
// came (10 minutes at 20 Hz, 12 s at 1 kHz) and `coarse` keeps the first and last extreme of
// every BUCKET_S of loop time (10 minutes at any rate), as the server's history does. On every
// connection the server sends its history first (load()), so a reload or a second tab draws
// what the first one draws; live batches then append, without the samples load() had.
// view() joins the levels and thins the result to a bounded number of points by min/max per
// time bucket, so a plot never draws more than it can show.

export const CAPACITY = 12000;
export const BUCKET_S = 0.1;

class Ring {
  constructor(names, capacity) {
    this.names = names;
    this.capacity = capacity;
    this.cols = Object.fromEntries(names.map((n) => [n, new Float64Array(capacity)]));
    this.list = names.map((n) => this.cols[n]);  // in the order of names
    this.head = 0;   // next write position
    this.size = 0;
  }

  /** One point: its values in the order of names. */
  push(row) {
    const h = this.head;
    for (let c = 0; c < row.length; c++) this.list[c][h] = row[c];
    this.head = (h + 1) % this.capacity;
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
}

/** The numeric columns of a batch, in a stable order ("t" first). */
export function batchColumns(batch) {
  const skip = new Set(['n0', 'count', 'mode', 'active', 'health', 'level', 'server']);
  return Object.keys(batch).filter((k) => !skip.has(k) && Array.isArray(batch[k])).sort((a, b) =>
    (a === 't' ? -1 : b === 't' ? 1 : a < b ? -1 : a > b ? 1 : 0));
}

export class History {
  /** capacity: raw samples kept (a log viewer's history holds a whole log). */
  constructor(capacity = CAPACITY) {
    this.capacity = capacity;
    this.reset([]);
  }

  reset(names) {
    this.names = names;
    this.raw = new Ring(names, this.capacity);
    this.coarse = new Ring(names, CAPACITY + 400);  // 10 minutes and more at two points per bucket
    const C = names.length;
    this.row = new Float64Array(C);       // scratch: a point being added
    this.flushRow = new Float64Array(C);  // scratch: a bucket's point
    this.bucket = { index: 0, n: 0, first: new Float64Array(C), last: new Float64Array(C), min: new Float64Array(C),
      max: new Float64Array(C), minAt: new Int32Array(C), maxAt: new Int32Array(C) };
    this.nextN = null;
    this.generation = (this.generation || 0) + 1;
    this.total = 0;
  }

  /**
   * Appends one live batch. Returns "reset" when the history had to start again (another
   * loop: the server restarted, or the columns changed), "appended", or "known" when every
   * sample of it was loaded already.
   */
  append(batch) {
    const names = batchColumns(batch);
    const count = batch.t.length;
    let first = 0;
    const sameServer = batch.server === undefined || this.server === undefined || batch.server === this.server;
    // The history's last samples may come again in the first live batches: skip them.
    if (sameServer && this.nextN !== null && batch.n0 < this.nextN) {
      first = Math.min(count, this.nextN - batch.n0);
      if (first === count) return 'known';
    }
    let result = 'appended';
    const sameColumns = names.length === this.names.length && names.every((n, i) => n === this.names[i]);
    const lastT = this.raw.size ? this.raw.at('t', this.raw.size - 1) : -Infinity;
    // Another server (a restart: its times may overlap the old one's), or time going back.
    if (!sameColumns || !sameServer || !(batch.t[first] > lastT)) {
      this.reset(names);
      result = 'reset';
      first = 0;
    }
    this.addRows(names.map((n) => batch[n]), first, count, false);
    this.nextN = batch.n0 + count;
    this.server = batch.server;
    this.total += count - first;
    return result;
  }

  /**
   * Replaces everything with the server's history: `chunks` are its history events in order
   * (coarse rows, then raw samples), `end` its history_end. The plots then show what any
   * other tab shows.
   */
  load(chunks, end) {
    const names = chunks.length ? batchColumns(chunks[chunks.length - 1]) : this.names;
    this.reset(names);
    this.server = end.server;
    for (const chunk of chunks) {
      this.addRows(names.map((n) => chunk[n] || []), 0, chunk.count, chunk.level === 'coarse');
      this.total += chunk.count;
    }
    this.nextN = typeof end.next_n === 'number' ? end.next_n : null;
    return 'reset';
  }

  /**
   * Rows from..count-1 of columns in the order of this.names (JSON arrays: null is a gap):
   * into the coarse ring as they are, or into the raw ring and the running bucket.
   */
  addRows(columns, from, count, coarse) {
    const row = this.row;
    const C = columns.length;
    for (let i = from; i < count; i++) {
      for (let c = 0; c < C; c++) {
        const v = columns[c][i];
        row[c] = v === null || v === undefined ? NaN : v;
      }
      if (coarse) {
        this.coarse.push(row);
      } else {
        this.raw.push(row);
        this.addToBucket(row);
      }
    }
  }

  /** The server's buckets: floor(t / BUCKET_S) with a millionth of slack (t = n Ts is rounded). */
  addToBucket(row) {
    const b = this.bucket;
    const index = Math.floor(row[0] / BUCKET_S + 1e-6);
    if (b.n > 0 && index !== b.index) this.flushBucket();
    if (b.n === 0) {
      b.index = index;
      b.first.set(row); b.min.set(row); b.max.set(row); b.minAt.fill(0); b.maxAt.fill(0);
    } else {
      for (let c = 1; c < row.length; c++) {
        const v = row[c];
        // NaN (a gap) never becomes an extreme, but gives way to the first number.
        if (v < b.min[c] || (Number.isNaN(b.min[c]) && !Number.isNaN(v))) { b.min[c] = v; b.minAt[c] = b.n; }
        if (v > b.max[c] || (Number.isNaN(b.max[c]) && !Number.isNaN(v))) { b.max[c] = v; b.maxAt[c] = b.n; }
      }
    }
    b.last.set(row);
    b.n++;
  }

  flushBucket() {
    const b = this.bucket;
    if (b.n === 1) {
      this.coarse.push(b.first);
    } else if (b.n > 1) {
      // Two points: the extreme that came first at the bucket's first time, the other at its last.
      const row = this.flushRow;  // not this.row: that is the point being added
      row[0] = b.first[0];
      for (let c = 1; c < row.length; c++) row[c] = b.minAt[c] <= b.maxAt[c] ? b.min[c] : b.max[c];
      this.coarse.push(row);
      row[0] = b.last[0];
      for (let c = 1; c < row.length; c++) row[c] = b.minAt[c] <= b.maxAt[c] ? b.max[c] : b.min[c];
      this.coarse.push(row);
    }
    b.n = 0;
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
   * Every point with t0 <= t <= t1 as rows of all columns, oldest first: the coarse level's
   * where the raw ring no longer reaches (coarseBefore: the time up to which rows are coarse,
   * or null), then the raw samples.
   */
  rows(t0, t1) {
    const out = [];
    let coarseBefore = null;
    if (!this.raw.size) return { names: this.names, rows: out, coarseBefore };
    const rawStart = this.raw.at('t', 0);
    const take = (ring, a, b) => {
      for (let i = a; i < b; i++) {
        const p = ring.pos(i);
        out.push(ring.list.map((col) => col[p]));
      }
    };
    if (t0 < rawStart && this.coarse.size) {
      const a = this.coarse.lowerBound(t0), b = this.coarse.lowerBound(Math.min(rawStart, t1));
      if (b > a) { take(this.coarse, a, b); coarseBefore = rawStart; }
    }
    take(this.raw, this.raw.lowerBound(t0), this.raw.lowerBound(t1 + 1e-9));
    return { names: this.names, rows: out, coarseBefore };
  }

  /**
   * Columns `names` (without "t") for t0 <= t <= t1 as [t, ...names] arrays, at most
   * about maxPoints long: the coarse level where the raw ring no longer reaches, then raw.
   */
  view(names, t0, t1, maxPoints) {
    const all = ['t', ...names];
    if (!this.raw.size) return all.map(() => []);
    // Coarse points only where the raw ring no longer reaches (it also holds the raw ring's own).
    const rawStart = this.raw.at('t', 0);
    const spans = [];
    if (t0 < rawStart && this.coarse.size) {
      const a = this.coarse.lowerBound(t0), b = this.coarse.lowerBound(Math.min(rawStart, t1));
      if (b > a) spans.push([this.coarse, a, b]);
    }
    const a = this.raw.lowerBound(t0), b = this.raw.lowerBound(t1 + 1e-9);
    if (b > a) spans.push([this.raw, a, b]);
    const points = spans.reduce((n, [, x, y]) => n + y - x, 0);
    // Straight from the rings into the plot's arrays, thinned on the way when there are more
    // points than the plot has room for: no intermediate copy of every point.
    const out = points > maxPoints ? thinSpans(spans, all, t0, t1, maxPoints) : copySpans(spans, all, points);
    for (let c = 1; c < out.length; c++) {
      const col = out[c];
      for (let i = 0; i < col.length; i++) if (Number.isNaN(col[i])) col[i] = null;  // a gap for uPlot
    }
    return out;
  }
}

function copySpans(spans, names, points) {
  const out = names.map(() => new Array(points));
  let w = 0;
  for (const [ring, a, b] of spans) {
    const cols = names.map((n) => ring.cols[n]);
    for (let i = a; i < b; i++, w++) {
      const p = ring.pos(i);
      for (let c = 0; c < cols.length; c++) out[c][w] = cols[c][p];
    }
  }
  return out;
}

/**
 * Min/max per time bucket of (t1 - t0) / (maxPoints / 2): at most two points per bucket, in the
 * order they came (a bucket of one or two points keeps them as they are). NaN never becomes an
 * extreme while the bucket has a number.
 */
function thinSpans(spans, names, t0, t1, maxPoints) {
  const buckets = Math.max(1, Math.floor(maxPoints / 2));
  const width = (t1 - t0) / buckets || 1;
  const C = names.length;
  const out = names.map(() => []);
  const lo = new Float64Array(C), hi = new Float64Array(C), loAt = new Int32Array(C), hiAt = new Int32Array(C);
  const first = new Float64Array(C), second = new Float64Array(C);
  let bucket = NaN, count = 0, tFirst = 0, tLast = 0;
  const flush = () => {
    if (count === 0) return;
    if (count === 1) {
      for (let c = 0; c < C; c++) out[c].push(first[c]);
    } else if (count === 2) {
      for (let c = 0; c < C; c++) out[c].push(first[c], second[c]);
    } else {
      out[0].push(tFirst, tLast);
      for (let c = 1; c < C; c++) {
        if (loAt[c] <= hiAt[c]) out[c].push(lo[c], hi[c]); else out[c].push(hi[c], lo[c]);
      }
    }
  };
  for (const [ring, a, b] of spans) {
    const cols = names.map((n) => ring.cols[n]);
    const t = cols[0];
    for (let i = a; i < b; i++) {
      const p = ring.pos(i);
      const k = Math.floor((t[p] - t0) / width);
      if (k !== bucket) {
        flush();
        bucket = k;
        count = 0;
        tFirst = t[p];
      }
      tLast = t[p];
      for (let c = 0; c < C; c++) {
        const v = cols[c][p];
        if (count === 0) { first[c] = v; lo[c] = v; hi[c] = v; loAt[c] = 0; hiAt[c] = 0; continue; }
        if (count === 1) second[c] = v;
        if (v < lo[c] || (Number.isNaN(lo[c]) && !Number.isNaN(v))) { lo[c] = v; loAt[c] = count; }
        if (v > hi[c] || (Number.isNaN(hi[c]) && !Number.isNaN(v))) { hi[c] = v; hiAt[c] = count; }
      }
      count++;
    }
  }
  flush();
  return out;
}
