// Browser tests of the server's safety: a hostile page on another origin cannot drive the
// motor, the dashboard's STOP gets through many tabs and a loaded server, and the dashboard
// works from both loopback names.

import assert from 'node:assert/strict';
import { mkdtemp, rm, writeFile } from 'node:fs/promises';
import net from 'node:net';
import os from 'node:os';
import path from 'node:path';
import { after, before, describe, it } from 'node:test';

import { api, launchBrowser, openDashboard, sleep, startServer, waitFor, watchConsole } from './harness.mjs';

let browser;
before(async () => { browser = await launchBrowser(); });
after(async () => { if (browser) await browser.close(); });

const quantile = (xs, q) => { const s = xs.slice().sort((a, b) => a - b); return s[Math.min(s.length - 1, Math.floor(q * s.length))]; };

/** Every trick a foreign page has to send a write to `target` without the user's consent. */
function hostilePage(target) {
  const body = JSON.stringify({ voltage_limit: 100, setpoint: 5, mode: 'pd' });
  return `<!doctype html><meta charset="utf-8"><title>innocent page</title>
<iframe name="sink" id="sink"></iframe>
<form id="form" method="POST" action="${target}api/commands" enctype="text/plain" target="sink">
  <input name='{"setpoint": 5, "x": "' value='"}'>
</form>
<form id="form2" method="POST" action="${target}api/runs" target="sink">
  <input name="kind" value="step"><input name="to" value="5">
</form>
<iframe id="framed" src="${target}"></iframe>
<script>
window.attempts = (async () => {
  const log = {};
  const tryIt = async (name, fn) => { try { log[name] = await fn(); } catch (e) { log[name] = 'threw: ' + e.message; } };
  await tryIt('fetch text/plain no-cors', () => fetch('${target}api/commands', { method: 'POST', mode: 'no-cors', headers: { 'Content-Type': 'text/plain' }, body: ${JSON.stringify(body)} }).then((r) => r.type));
  await tryIt('fetch json (preflight)', () => fetch('${target}api/commands', { method: 'POST', headers: { 'Content-Type': 'application/json' }, body: ${JSON.stringify(body)} }).then((r) => r.status));
  await tryIt('fetch PATCH config', () => fetch('${target}api/config', { method: 'PATCH', mode: 'no-cors', body: ${JSON.stringify(body)} }).then((r) => r.type));
  await tryIt('sendBeacon', () => navigator.sendBeacon('${target}api/commands', new Blob([${JSON.stringify(body)}], { type: 'text/plain' })));
  await tryIt('read state', () => fetch('${target}api/state').then((r) => r.status));
  await tryIt('websocket', () => new Promise((resolve) => {
    const ws = new WebSocket('${target.replace('http:', 'ws:')}api/stream');
    let got = 0;
    ws.onmessage = () => { got++; };
    ws.onclose = (e) => resolve('closed ' + e.code + ' after ' + got + ' messages');
    setTimeout(() => resolve('still open after ' + got + ' messages'), 3000);
  }));
  document.getElementById('form').submit();
  await new Promise((r) => setTimeout(r, 500));
  document.getElementById('form2').submit();
  await new Promise((r) => setTimeout(r, 500));
  let framedReadable;
  try { framedReadable = !!document.getElementById('framed').contentDocument?.querySelector('#stop'); } catch { framedReadable = false; }
  log['framed dashboard readable'] = framedReadable;
  return log;
})();
</script>`;
}

describe('a hostile page on another origin', { timeout: 60000 }, () => {
  let target;
  let hostile;
  let hostileDir;
  before(async () => {
    target = await startServer({ period: 0.01 });
    hostileDir = await mkdtemp(path.join(os.tmpdir(), 'selftune-hostile-'));
    await writeFile(path.join(hostileDir, 'index.html'), hostilePage(target.url));
    // Another server is the simplest foreign origin here: its page is the attacker's.
    hostile = await startServer({ period: 0.05, webDir: hostileDir });
  });
  after(async () => {
    if (hostile) await hostile.stop();
    if (target) await target.stop();
    if (hostileDir) await rm(hostileDir, { recursive: true, force: true });
  });

  it('changes nothing and starts no run, whatever it tries', async (t) => {
    const before = (await api(target, 'api/config')).body;
    const page = await browser.context.newPage();
    watchConsole(page);
    await page.goto(hostile.url, { waitUntil: 'load' });
    const attempts = await page.evaluate(() => window.attempts);
    t.diagnostic(`attempts: ${JSON.stringify(attempts)}`);
    await sleep(500);
    const afterConfig = (await api(target, 'api/config')).body;
    assert.deepEqual(afterConfig, before);
    assert.deepEqual((await api(target, 'api/runs')).body, []);
    assert.equal(attempts['framed dashboard readable'], false);
    assert.match(attempts.websocket, /^closed/);
    assert.notEqual(attempts['fetch json (preflight)'], 200);
    await page.close();
  });
});

describe('STOP from the dashboard', { timeout: 120000 }, () => {
  let server;
  before(async () => { server = await startServer({ period: 0.01 }); });
  after(async () => { if (server) await server.stop(); });

  /** Clicks STOP and times it until the page shows the loop's acknowledgement. */
  async function timedStop(page) {
    // The previous STOP is latched: released first, as an operator would with Resume.
    const armed = await api(server, 'api/commands', { method: 'POST', body: [{ resume: true }, { mode: 'pd', setpoint: 0.3 }] });
    assert.equal(armed.status, 200);
    await page.evaluate(() => { document.getElementById('stop-answer').textContent = ''; });
    return page.evaluate(() => new Promise((resolve) => {
      const answer = document.getElementById('stop-answer');
      const t0 = performance.now();
      const observer = new MutationObserver(() => {
        if (answer.textContent.startsWith('stopped')) { observer.disconnect(); resolve(performance.now() - t0); }
        if (answer.textContent.startsWith('not applied')) { observer.disconnect(); resolve(Infinity); }
      });
      observer.observe(answer, { childList: true, characterData: true, subtree: true });
      document.getElementById('stop').click();
    }));
  }

  it('is answered from the seventh tab of one browser (six dashboards would use up HTTP/1.1)', async (t) => {
    const tabs = [];
    for (let i = 0; i < 7; i++) tabs.push((await openDashboard(browser.context, server)).page);
    await waitFor('seven streams', async () => (await api(server, 'api/state')).body.stream_clients >= 7);
    const ms = await timedStop(tabs[6]);
    t.diagnostic(`STOP from the 7th tab answered in ${ms.toFixed(1)} ms`);
    assert.ok(ms < 1000, `${ms} ms`);
    assert.equal((await api(server, 'api/state')).body.status.mode, 'off');
    for (const p of tabs) await p.close();
  });

  it('is applied and answered within 200 ms (p95) with 64 streams and 80 slowloris connections open', async (t) => {
    const { page } = await openDashboard(browser.context, server);
    const port = server.port;
    // 63 streams besides the page's own, read in full by this process.
    const controllers = [];
    for (let i = 0; i < 63; i++) {
      const ac = new AbortController();
      controllers.push(ac);
      fetch(new URL('api/stream', server.url), { signal: ac.signal }).then(async (r) => {
        for await (const chunk of r.body) void chunk;
      }).catch(() => {});
    }
    // 80 slowloris connections, a header byte every second, opened again when closed.
    let stopping = false;
    const sockets = new Set();
    const slow = () => {
      if (stopping) return;
      const s = net.connect(port, '127.0.0.1');
      sockets.add(s);
      s.on('error', () => {});
      s.on('close', () => { sockets.delete(s); setTimeout(slow, 100); });
      s.write('GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ');
      const drip = setInterval(() => { if (s.writable) s.write('a'); else clearInterval(drip); }, 1000);
      s.on('close', () => clearInterval(drip));
    };
    for (let i = 0; i < 80; i++) slow();
    await waitFor('64 streams', async () => (await api(server, 'api/state')).body.stream_clients >= 64, { timeoutMs: 15000 });
    await sleep(500);
    const times = [];
    for (let i = 0; i < 20; i++) times.push(await timedStop(page));
    stopping = true;
    for (const s of sockets) s.destroy();
    for (const ac of controllers) ac.abort();
    const p50 = quantile(times, 0.5), p95 = quantile(times, 0.95);
    t.diagnostic(`dashboard STOP under 64 streams + 80 slowloris: p50 ${p50.toFixed(1)} ms, p95 ${p95.toFixed(1)} ms, max ${Math.max(...times).toFixed(1)} ms`);
    assert.ok(p95 < 200, `p95 ${p95} ms`);
    assert.equal((await api(server, 'api/state')).body.status.mode, 'off');
    await page.close();
  });
});

describe('the dashboard from both loopback names', { timeout: 60000 }, () => {
  let server;
  before(async () => { server = await startServer({ period: 0.02 }); });
  after(async () => { if (server) await server.stop(); });

  for (const name of ['localhost', '127.0.0.1']) {
    it(`drives the loop from http://${name}`, async () => {
      const page = await browser.context.newPage();
      const errors = watchConsole(page);
      await page.goto(`http://${name}:${server.port}/`, { waitUntil: 'load' });
      await waitFor('connected', () => page.locator('#conn').textContent().then((x) => x === 'connected'));
      const setpoint = name === 'localhost' ? 0.4 : 0.6;
      await page.fill('#in-setpoint', String(setpoint));
      await page.press('#in-setpoint', 'Enter');
      await waitFor(`setpoint ${setpoint}`, async () => (await api(server, 'api/state')).body.settings.setpoint === setpoint);
      assert.deepEqual(errors, []);
      await page.close();
    });
  }
});
