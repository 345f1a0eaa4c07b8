// The live stream: one WebSocket on api/stream that reconnects by itself.
//
// A WebSocket rather than the same URL's Server-Sent Events: a browser allows six HTTP/1.1
// connections per server across all its tabs, and every open EventSource holds one, so six
// dashboards would leave none for a STOP. WebSockets do not count against that limit.
//
// It asks for the server's sample history, which comes after the first status on every
// connection: a reconnect fills the gap it left. Events dispatched: "status" (detail: the
// state, as GET api/state), "history" (detail: {chunks, end}, the history events gathered up
// to history_end), "samples" (detail: one columnar batch), "run" (detail: a run that changed
// state), "connection" (detail: "connecting" | "connected" | "reconnecting").

const STALL_MS = 5000;   // no event for this long while connected: the connection is dead
const RETRY_MS = 1000;   // wait before opening again after a close

function streamUrl(path) {
  const url = new URL(path, window.location.href);
  url.protocol = url.protocol === 'https:' ? 'wss:' : 'ws:';
  return url.href;
}

export class Stream extends EventTarget {
  constructor(url = 'api/stream?history=1') {
    super();
    this.url = url;
    this.state = 'connecting';
    this.everConnected = false;
    this.batches = 0;
    this.socket = null;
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
    let socket;
    try {
      socket = new WebSocket(streamUrl(this.url));
    } catch {
      this.retryTimer = setTimeout(() => this.open(), RETRY_MS);
      return;
    }
    this.socket = socket;
    this.chunks = [];
    this.lastEvent = performance.now();
    socket.onopen = () => {
      if (socket !== this.socket) return;
      this.everConnected = true;
      this.lastEvent = performance.now();
      this.setState('connected');
    };
    socket.onclose = () => {
      if (socket !== this.socket) return;
      this.socket = null;
      this.setState(this.lostState());
      this.retryTimer = setTimeout(() => this.open(), RETRY_MS);
    };
    socket.onmessage = (m) => {
      if (socket !== this.socket) return;
      let message;
      try { message = JSON.parse(m.data); } catch { return; }
      if (!message || typeof message.event !== 'string') return;
      if (message.event === 'samples') this.batches++;
      if (message.event === 'history') { this.chunks.push(message.data); this.lastEvent = performance.now(); return; }
      if (message.event === 'history_end') {
        const chunks = this.chunks;
        this.chunks = [];
        return this.deliver('history', { chunks, end: message.data });
      }
      this.deliver(message.event, message.data);
    };
  }

  reopen() {
    const socket = this.socket;
    this.socket = null;
    if (socket) socket.close();
    this.setState(this.lostState());
    clearTimeout(this.retryTimer);
    this.retryTimer = setTimeout(() => this.open(), RETRY_MS);
  }

  deliver(type, detail) {
    this.lastEvent = performance.now();
    if (this.state !== 'connected') { this.everConnected = true; this.setState('connected'); }
    this.dispatchEvent(new CustomEvent(type, { detail }));
  }
}
