// The z-plane map (SVG): unit circle, estimated plant poles (x) and zeros (o), the desired
// closed-loop poles and the observer poles (diamonds) and, while the pole-placement controller
// runs, the closed-loop poles of its design (dots). "Fit" zooms onto the dominant poles, the
// ones near the unit circle, with z = 1 in view: at fast loop rates they crowd there.

const NS = 'http://www.w3.org/2000/svg';
const SIZE = 300;
const KINDS = [
  ['plant_poles', 'plant', 'plant pole'],
  ['plant_zeros', 'zero', 'plant zero'],
  ['desired_poles', 'desired', 'desired pole'],
  ['observer_poles', 'desired', 'observer pole'],
  ['closed_loop_poles', 'closed', 'closed-loop pole'],
];

function el(name, attrs = {}, parent = null) {
  const e = document.createElementNS(NS, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, String(v));
  if (parent) parent.appendChild(e);
  return e;
}

const finitePoint = (p) => Array.isArray(p) && Number.isFinite(p[0]) && Number.isFinite(p[1]);
const complex = ([re, im]) => (Math.abs(im) < 5e-7 ? re.toFixed(4) : `${re.toFixed(4)} ${im < 0 ? '−' : '+'} ${Math.abs(im).toFixed(4)}j`);

export class ZPlane {
  constructor(container, textEl) {
    this.container = container;
    this.textEl = textEl;
    this.fit = false;
    this.poles = null;
    this.svg = el('svg', { viewBox: `0 0 ${SIZE} ${SIZE}`, role: 'img', 'aria-label': 'z-plane map of poles and zeros' }, container);
  }

  setFit(fit) { this.fit = fit; this.render(this.poles, this.active); }

  /** The window [cx, cy, half-width] that shows what matters. */
  window(points, dominant) {
    if (this.fit && points.length) {
      // The poles that set the response (|z| >= 0.5), and z = 1 where they converge as Ts shrinks;
      // the zeros and the poles near the origin would only widen the window.
      const near = dominant.filter((p) => Math.hypot(p[0], p[1]) >= 0.5);
      const fitted = [...(near.length ? near : points), [1, 0]];
      const re = fitted.map((p) => p[0]), im = fitted.map((p) => p[1]);
      const x0 = Math.min(...re), x1 = Math.max(...re), y0 = Math.min(...im), y1 = Math.max(...im);
      const half = Math.max(0.01, 0.6 * Math.max(x1 - x0, y1 - y0));
      return [(x0 + x1) / 2, (y0 + y1) / 2, half];
    }
    const far = points.reduce((m, p) => Math.max(m, Math.abs(p[0]), Math.abs(p[1])), 0);
    return [0, 0, Math.min(4, Math.max(1.2, far * 1.08))];
  }

  /** poles: the state's poles; active: the controller running (closed-loop poles for adaptive only). */
  render(poles, active) {
    this.poles = poles;
    this.active = active;
    const svg = this.svg;
    while (svg.firstChild) svg.removeChild(svg.firstChild);
    if (!poles) return;
    const shown = (key) => key !== 'closed_loop_poles' || active === 'adaptive';
    const all = KINDS.filter(([key]) => shown(key)).flatMap(([key]) => (poles[key] || []).filter(finitePoint));
    const dominant = ['plant_poles', 'desired_poles', 'closed_loop_poles'].filter(shown)
      .flatMap((key) => (poles[key] || []).filter(finitePoint));
    const [cx, cy, half] = this.window(all, dominant);
    const scale = SIZE / (2 * half);
    const px = (re) => SIZE / 2 + (re - cx) * scale;
    const py = (im) => SIZE / 2 - (im - cy) * scale;
    const inside = (v) => Math.min(SIZE - 4, Math.max(4, v));

    el('rect', { x: 0, y: 0, width: SIZE, height: SIZE, class: 'zbg' }, svg);
    el('line', { x1: 0, x2: SIZE, y1: py(0), y2: py(0), class: 'zaxis' }, svg);
    el('line', { x1: px(0), x2: px(0), y1: 0, y2: SIZE, class: 'zaxis' }, svg);
    el('circle', { cx: px(0), cy: py(0), r: scale, class: 'zunit' }, svg);
    const label = el('text', { x: 6, y: SIZE - 8, class: 'zlabel' }, svg);
    label.textContent = `Re ${(cx - half).toFixed(3)} … ${(cx + half).toFixed(3)}`;
    const label2 = el('text', { x: 6, y: 16, class: 'zlabel' }, svg);
    label2.textContent = `Im ${(cy - half).toFixed(3)} … ${(cy + half).toFixed(3)}`;

    const lines = [];
    for (const [key, cls, name] of KINDS) {
      if (!shown(key)) {
        lines.push(`${name}s: not shown (the ${active || 'no'} controller is running, not pole placement)`);
        continue;
      }
      const list = (poles[key] || []).filter(finitePoint);
      lines.push(`${name}s: ${list.length ? list.map(complex).join(', ') : 'none'}`);
      for (const p of list) {
        const x = inside(px(p[0])), y = inside(py(p[1]));
        const g = el('g', { class: `zm ${cls}` }, svg);
        const title = el('title', {}, g);
        title.textContent = `${name} ${complex(p)}`;
        if (cls === 'plant') {
          el('line', { x1: x - 6, y1: y - 6, x2: x + 6, y2: y + 6 }, g);
          el('line', { x1: x - 6, y1: y + 6, x2: x + 6, y2: y - 6 }, g);
        } else if (cls === 'zero') {
          el('circle', { cx: x, cy: y, r: 6 }, g);
        } else if (cls === 'desired') {
          el('rect', { x: x - 5, y: y - 5, width: 10, height: 10, transform: `rotate(45 ${x} ${y})` }, g);
        } else {
          el('circle', { cx: x, cy: y, r: 3.5 }, g);
        }
      }
    }
    this.container.dataset.plantPoles = String((poles.plant_poles || []).length);
    this.container.dataset.closedLoopPoles = shown('closed_loop_poles') ? String((poles.closed_loop_poles || []).length) : '0';
    this.container.dataset.window = JSON.stringify([cx, cy, half]);
    if (this.textEl) this.textEl.textContent = lines.join('; ');
  }
}
