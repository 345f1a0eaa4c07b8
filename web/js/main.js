// Wiring: the stream feeds the history, the plots and the panels; everything shown comes from
// the server: its sample history on connecting, then the live samples, and status events
// (on every change and at least once a second, for loop timing, poles and run progress).

import { setTokenPrompt } from './api.js';
import { Controls } from './controls.js';
import { History, batchColumns } from './history.js';
import { Plots } from './plots.js';
import { RunsList } from './runs.js';
import { StatusPanel } from './status.js';
import { Presets } from './presets.js';
import { Stream } from './stream.js';
import { Tools } from './tools.js';
import { askTokenDialog } from './token.js';
import { ZPlane } from './zplane.js';

const $ = (id) => document.getElementById(id);

const history = new History();
const plots = new Plots(history, document.querySelector('.plots'));
const zplane = new ZPlane($('zplane'), $('zplane-text'));
const status = new StatusPanel();
const tools = new Tools(plots, history, {
  banner: $('viewer-banner'), label: $('viewer-label'), back: $('viewer-back'), message: $('tools-message'),
  png: $('export-png'), csv: $('export-csv'), file: $('open-log'), experiment: $('run-experiment'), overlay: $('plot-overlay'),
});
tools.driver = () => (state && state.driver && state.driver.name) || '';
const runs = new RunsList($('runs'), {
  view: (run) => tools.openRun(run),
  overlay: (run, on) => tools.toggleOverlay(run, on),
  overlaid: (id) => tools.selected.has(id),
  listed: (list) => tools.runsChanged(list),
});
const controls = new Controls(document.querySelector('body'), { onRunStarted: () => runs.refresh() });
const stream = new Stream('api/stream?history=1');
const presets = new Presets($('presets'), {
  settings: () => state && state.settings,
  onApplied: (res) => controls.sync(res.settings, res.seq),
});
setTokenPrompt(askTokenDialog);

let state = null;
let columns = [];

function applyState(next) {
  if (!next) return;
  state = next;
  status.render(next);
  controls.sync(next.settings, next.applied_seq);
  controls.observe(next);
  zplane.render(next.poles, next.status && next.status.active);
  if (columns.length && !tools.viewing) plots.configure(columns, next.true_parameters);
  status.connection(stream.state, stream.batches, next.stream_clients);
}

stream.addEventListener('status', (e) => {
  applyState(e.detail);
  runs.progress(e.detail.run);
});

// Arrival latency of each batch (Date.now() - wall_ms of its newest sample), beside the
// display latency the plots record: the difference is the page's own share.
const arrivals = [];
stream.addEventListener('samples', (e) => {
  const batch = e.detail;
  const wall = batch.wall_ms && batch.wall_ms[batch.wall_ms.length - 1];
  if (Number.isFinite(wall)) {
    arrivals.push(Date.now() - wall);
    if (arrivals.length > 2000) arrivals.splice(0, arrivals.length - 2000);
  }
  if (history.append(batch) === 'reset') historyReset(batch);
  plots.requestDraw();
});

function historyReset(batch) {
  columns = batchColumns(batch);
  if (tools.viewing) return;  // the viewer's plots stay; Back to live builds them again
  plots.configure(columns, state && state.true_parameters);
  plots.historyReset();
}

// The server's history on every connection: it replaces what this page had (a reconnect's
// gap included); the view stays where it was unless the server is another one.
stream.addEventListener('history', (e) => {
  const { chunks, end } = e.detail;
  const otherServer = history.server !== undefined && history.server !== end.server;
  history.load(chunks, end);
  if (!chunks.length) return;
  const last = chunks[chunks.length - 1];
  const names = batchColumns(last);
  if (otherServer || names.join() !== columns.join()) {
    historyReset(last);
  } else if (!tools.viewing) {
    plots.dataReplaced();
  }
  plots.requestDraw();
});

// A run started, finished, failed or was interrupted: the table shows it at once.
stream.addEventListener('run', () => runs.refresh());

stream.addEventListener('connection', (e) => {
  status.connection(e.detail, stream.batches, state && state.stream_clients);
  if (e.detail === 'connected') {
    controls.resetSeq();  // perhaps a new server, whose command numbers start at 0
    runs.refresh();
    presets.refresh();
  }
});

plots.onDraw = () => status.live(history, plots.latencyQuantile(0.5), plots.latencyQuantile(0.95));
plots.onChange = (mode) => {
  $('pause').setAttribute('aria-pressed', String(mode !== 'live'));
  $('pause').textContent = mode === 'live' ? 'Pause' : 'Resume';
  $('view-state').textContent = mode === 'live' ? 'live' : mode === 'paused' ? 'paused' : 'zoomed (paused)';
};

for (const button of document.querySelectorAll('#span button')) {
  button.addEventListener('click', () => {
    for (const b of document.querySelectorAll('#span button')) b.setAttribute('aria-pressed', String(b === button));
    plots.setSpan(Number(button.dataset.span));
  });
}
$('pause').addEventListener('click', () => (plots.mode === 'live' ? plots.pause() : plots.resume()));

// Shortcuts, outside fields and dialogs: P pauses or resumes, 1-4 choose the window (Esc is
// STOP, in controls.js).
document.addEventListener('keydown', (e) => {
  if (e.defaultPrevented || e.ctrlKey || e.metaKey || e.altKey) return;
  const t = e.target;
  if (t.closest && (t.closest('dialog') || t.matches('input, select, textarea'))) return;
  if (e.key === 'p' || e.key === 'P') { $('pause').click(); e.preventDefault(); return; }
  const span = document.querySelectorAll('#span button')[Number(e.key) - 1];
  if (/^[1-4]$/.test(e.key) && span) { span.click(); e.preventDefault(); }
});
$('zplane-fit').addEventListener('click', (e) => {
  const on = e.currentTarget.getAttribute('aria-pressed') !== 'true';
  e.currentTarget.setAttribute('aria-pressed', String(on));
  zplane.setFit(on);
});

// The header wraps on narrow screens: the sticky plots sit under its real height.
const header = document.querySelector('header.top');
new ResizeObserver(() => document.documentElement.style.setProperty('--header-h', `${header.offsetHeight}px`)).observe(header);

stream.start();
runs.refresh();

// For the browser tests and for curious users: the live objects, read-only by convention.
window.selftune = {
  history, stream, controls, runs, zplane, tools, presets,
  get plots() { return plots.plots; },
  get view() { return { mode: plots.mode, x: (plots.mode === 'live' ? plots.x : plots.range).slice(), span: plots.span }; },
  get state() { return state; },
  latencies: () => plots.latencies.slice(),
  arrivals: () => arrivals.slice(),
  draws: () => plots.draws,
  firstDrawAt: () => plots.firstDrawAt,
};
