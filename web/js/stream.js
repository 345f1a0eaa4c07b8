// The live stream: one EventSource on api/stream that reconnects by itself.
//
// Events dispatched: "status" (detail: the state, as GET api/state), "samples" (detail: one
// columnar batch), "connection" (detail: "connecting" | "connected" | "reconnecting").

const STALL_MS = 5000;   // no event for this long while connected: the connection is dead
const RETRY_MS = 1000;   // after the browser gave up (HTTP error, bad content type)

export class Stream extends EventTarget {
  constructor(url = 'api/stream') {
    super();
    this.url = url;
    this.state = 'connecting';
    this.everConnected = false;
    this.batches = 0;
    this.source = null;
    this.lastEvent = 0;
    this.retryTimer = 0;
    this.watchdog = 0;
  }

  start() {
    this.open();
    this.watchdog = setInterval(() => {
      if (this.state === 'connected' && performance.now() - this.lastEvent > STALL_MS) this.reopen();
    }, 1000);
  }

  setState(state) {
    if (state === this.state) return;
    this.state = state;
    this.dispatchEvent(new CustomEvent('connection', { detail: state }));
  }

  lostState() { return this.everConnected ? 'reconnecting' : 'connecting'; }

  open() {
    clearTimeout(this.retryTimer);
    const source = new EventSource(this.url);
    this.source = source;
    this.lastEvent = performance.now();
    source.onopen = () => {
      this.everConnected = true;
      this.lastEvent = performance.now();
      this.setState('connected');
    };
    source.onerror = () => {
      if (source !== this.source) return;
      this.setState(this.lostState());
      // CONNECTING: the browser retries by itself (the server's "retry: 1000").
      if (source.readyState === EventSource.CLOSED) this.retryTimer = setTimeout(() => this.open(), RETRY_MS);
    };
    source.addEventListener('status', (e) => this.deliver('status', e.data));
    source.addEventListener('samples', (e) => { this.batches++; this.deliver('samples', e.data); });
  }

  reopen() {
    if (this.source) this.source.close();
    this.source = null;
    this.setState(this.lostState());
    this.retryTimer = setTimeout(() => this.open(), RETRY_MS);
  }

  deliver(type, data) {
    this.lastEvent = performance.now();
    if (this.state !== 'connected') { this.everConnected = true; this.setState('connected'); }
    let detail;
    try { detail = JSON.parse(data); } catch { return; }
    this.dispatchEvent(new CustomEvent(type, { detail }));
  }
}
