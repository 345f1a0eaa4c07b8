// Wiring: the stream feeds the history, the plots and the panels; everything shown comes from
// the server (status events, and GET api/state once a second for loop timing and poles, which
// change without a status event).

import { getState, setTokenPrompt } from './api.js';
import { Controls } from './controls.js';
import { History, batchColumns } from './history.js';
import { Plots } from './plots.js';
import { RunsList } from './runs.js';
import { StatusPanel } from './status.js';
import { Stream } from './stream.js';
import { askTokenDialog } from './token.js';
import { ZPlane } from './zplane.js';

const POLL_MS = 1000;
const $ = (id) => document.getElementById(id);

const history = new History();
const plots = new Plots(history, document.querySelector('.plots'));
const zplane = new ZPlane($('zplane'), $('zplane-text'));
const status = new StatusPanel();
const runs = new RunsList($('runs'));
const controls = new Controls(document.querySelector('body'), { onRunStarted: () => runs.refresh() });
const stream = new Stream('api/stream');
setTokenPrompt(askTokenDialog);

let state = null;
let columns = [];

function applyState(next) {
  if (!next) return;
  state = next;
  status.render(next);
  controls.sync(next.settings, next.applied_seq);
  zplane.render(next.poles);
  if (columns.length) plots.configure(columns, next.true_parameters);
  status.connection(stream.state, stream.batches, next.stream_clients);
}

stream.addEventListener('status', (e) => {
  applyState(e.detail);
  runs.refresh();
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
  if (history.append(batch) === 'reset') {
    columns = batchColumns(batch);
    plots.configure(columns, state && state.true_parameters);
    plots.historyReset();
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
$('zplane-fit').addEventListener('click', (e) => {
  const on = e.currentTarget.getAttribute('aria-pressed') !== 'true';
  e.currentTarget.setAttribute('aria-pressed', String(on));
  zplane.setFit(on);
});

setInterval(async () => {
  if (stream.state !== 'connected' || document.hidden) return;
  try { applyState(await getState()); } catch { /* the stream shows the connection state */ }
}, POLL_MS);

stream.start();
runs.refresh();

// For the browser tests and for curious users: the live objects, read-only by convention.
window.selftune = {
  history, stream, controls, runs, zplane,
  get plots() { return plots.plots; },
  get view() { return { mode: plots.mode, x: (plots.mode === 'live' ? plots.x : plots.range).slice(), span: plots.span }; },
  get state() { return state; },
  latencies: () => plots.latencies.slice(),
  arrivals: () => arrivals.slice(),
  draws: () => plots.draws,
};
