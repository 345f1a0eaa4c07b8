// HTTP client for the SelfTune API: JSON in and out, the write token, errors with their field.
//
// A write the server answers with 401 asks for the token once (through the prompt set with
// setTokenPrompt), keeps it in sessionStorage for this tab and repeats the request.

const TOKEN_KEY = 'selftune.token';

/** An answer other than 2xx; `field` is the server's "field" (the setting at fault), or "". */
export class ApiError extends Error {
  constructor(status, body) {
    super((body && body.error) || `HTTP ${status}`);
    this.status = status;
    this.field = (body && typeof body.field === 'string') ? body.field : '';
    this.body = body;
  }
}

let tokenPrompt = async () => null;
let pendingPrompt = null;

/** fn(reason) resolves to a token string, or null when the user declines. */
export function setTokenPrompt(fn) { tokenPrompt = fn; }

function storedToken() {
  try { return sessionStorage.getItem(TOKEN_KEY); } catch { return null; }
}

function storeToken(token) {
  try { sessionStorage.setItem(TOKEN_KEY, token); } catch { /* private mode: keep none */ }
}

// Concurrent 401s share one prompt.
function askToken(reason) {
  if (!pendingPrompt) pendingPrompt = tokenPrompt(reason).finally(() => { pendingPrompt = null; });
  return pendingPrompt;
}

async function request(method, path, body) {
  for (let attempt = 0; ; attempt++) {
    const headers = { Accept: 'application/json' };
    const token = storedToken();
    if (token) headers.Authorization = `Bearer ${token}`;
    if (body !== undefined) headers['Content-Type'] = 'application/json';
    const res = await fetch(path, {
      method, headers, cache: 'no-store',
      body: body === undefined ? undefined : JSON.stringify(body),
    });
    const text = await res.text();
    let data = null;
    try { data = text ? JSON.parse(text) : null; } catch { data = { error: text.trim() }; }
    if (res.status === 401 && attempt < 3) {
      const next = await askToken(token ? 'rejected' : 'needed');
      if (!next) throw new ApiError(401, data);
      storeToken(next);
      continue;
    }
    if (!res.ok) throw new ApiError(res.status, data);
    return data;
  }
}

export const getState = () => request('GET', 'api/state');
export const getConfig = () => request('GET', 'api/config');
export const getRuns = () => request('GET', 'api/runs');
/** One command object or an array of them; resolves to {ok, seq, applied, settings}. */
export const sendCommand = (command) => request('POST', 'api/commands', command);
/** The emergency stop: needs no token and no body; latched until {resume: true}. */
export const stopNow = () => request('POST', 'api/stop');
/** {kind: "step", to, duration} or {kind: "prbs", duration, amplitude}; resolves to the run. */
export const startRun = (run) => request('POST', 'api/runs', run);
export const runLogUrl = (id) => `api/runs/${encodeURIComponent(id)}/log.csv`;
export const getPresets = () => request('GET', 'api/presets');
/** Creates or replaces the preset `name` with a partial settings object. */
export const putPreset = (name, settings) => request('PUT', `api/presets/${encodeURIComponent(name)}`, settings);
export const deletePreset = (name) => request('DELETE', `api/presets/${encodeURIComponent(name)}`);
/** An experiment document, run in virtual time on the server's simulator; resolves to {name, summary, samples, csv}. */
export const runExperiment = (doc) => request('POST', 'api/experiments', doc);
