// Browser tests of the dashboard's write token and of its stream across a server restart,
// with a 10 ms loop (several samples per stream batch).

import assert from 'node:assert/strict';
import { after, before, describe, it } from 'node:test';

import { api, lastPlotted, launchBrowser, openDashboard, startServer, waitFor } from './harness.mjs';

const TOKEN = 's3cret-token';
let browser;

before(async () => { browser = await launchBrowser(); });
after(async () => { if (browser) await browser.close(); });

describe('write token', { timeout: 60000 }, () => {
  let server;
  before(async () => { server = await startServer({ period: 0.01, token: TOKEN }); });
  after(async () => { if (server) await server.stop(); });

  it('asks for the token once, keeps it for the session, and commands work', async () => {
    const { page, errors } = await openDashboard(browser.context, server);
    // Count the prompts: every time the dialog opens.
    await page.evaluate(() => {
      window.tokenPrompts = 0;
      const dialog = document.getElementById('token-dialog');
      new MutationObserver(() => { if (dialog.open) window.tokenPrompts++; }).observe(dialog, { attributes: true, attributeFilter: ['open'] });
    });
    assert.equal((await api(server, 'api/commands', { method: 'POST', body: { setpoint: 0.7 } })).status, 401);

    await page.fill('#in-setpoint', '0.7');
    await page.click('#f-setpoint button[type=submit]');
    await page.waitForSelector('#token-dialog[open]');
    assert.match(await page.locator('#token-why').textContent(), /needs a write token/);
    await page.fill('#token-input', TOKEN);
    await page.click('#token-ok');
    await waitFor('setpoint 0.7 on the server', async () => (await api(server, 'api/state')).body.settings.setpoint === 0.7);
    await waitFor('the answer', () => page.locator('#f-setpoint .answer').textContent().then((x) => x.startsWith('applied')));
    assert.equal(await page.evaluate(() => sessionStorage.getItem('selftune.token')), TOKEN);

    // More commands: no second prompt.
    await page.fill('#in-setpoint', '0.3');
    await page.press('#in-setpoint', 'Enter');
    await waitFor('setpoint 0.3', async () => (await api(server, 'api/state')).body.settings.setpoint === 0.3);
    await page.click('#in-mode button[value=auto]');
    await waitFor('mode auto', async () => (await api(server, 'api/state')).body.settings.mode === 'auto');

    assert.equal(await page.evaluate(() => window.tokenPrompts), 1);

    // A reload keeps the session's token and shows the server's values.
    await page.reload({ waitUntil: 'load' });
    await waitFor('setpoint input from the server', async () => (await page.inputValue('#in-setpoint')) === '0.3');
    await page.click('#in-mode button[value=pd]');
    await waitFor('mode pd', async () => (await api(server, 'api/state')).body.settings.mode === 'pd');
    assert.equal(await page.locator('#token-dialog[open]').count(), 0);
    await page.close();
    // The 401 that made the prompt appear is the browser's only console note.
    assert.deepEqual(errors.filter((e) => !e.includes('status of 401')), []);
    assert.ok(errors.filter((e) => e.includes('status of 401')).length <= 1, errors.join('\n'));
  });

  it('asks again when the token is wrong', async () => {
    const { page } = await openDashboard(browser.context, server);
    await page.evaluate(() => sessionStorage.setItem('selftune.token', 'wrong'));
    await page.fill('#in-setpoint', '0.4');
    await page.click('#f-setpoint button[type=submit]');
    await page.waitForSelector('#token-dialog[open]');
    assert.match(await page.locator('#token-why').textContent(), /did not accept/);
    await page.fill('#token-input', TOKEN);
    await page.click('#token-ok');
    await waitFor('setpoint 0.4', async () => (await api(server, 'api/state')).body.settings.setpoint === 0.4);
    await page.close();
  });
});

describe('stream reconnection', { timeout: 60000 }, () => {
  let server;
  after(async () => { if (server) await server.stop(); });

  it('reconnects by itself after the server restarts on the same port', async (t) => {
    server = await startServer({ period: 0.01 });
    const port = server.port;
    const { page, errors } = await openDashboard(browser.context, server);
    await waitFor('connected', () => page.locator('#conn').textContent().then((x) => x === 'connected'));
    await waitFor('several samples per batch', () => page.evaluate(() => window.selftune.history.total > 50));
    const before = await lastPlotted(page, 'position', 'y position');
    const generation = await page.evaluate(() => window.selftune.history.generation);

    await server.stop();
    await waitFor('"reconnecting" shown', () => page.locator('#conn').textContent().then((x) => x === 'reconnecting'));
    assert.equal(await page.getAttribute('#conn', 'data-state'), 'reconnecting');

    server = await startServer({ period: 0.01, port });
    assert.equal(server.port, port);
    const t0 = Date.now();
    await waitFor('connected again', () => page.locator('#conn').textContent().then((x) => x === 'connected'), { timeoutMs: 15000 });
    t.diagnostic(`reconnected ${Date.now() - t0} ms after the new server printed its banner`);
    // The new server's loop starts at t = 0: the history starts again and the plots advance.
    await waitFor('a new history', () => page.evaluate((g) => window.selftune.history.generation > g, generation));
    const first = await waitFor('new samples plotted', async () => {
      const p = await lastPlotted(page, 'position', 'y position');
      return p.n > 5 && p.t < before.t + 5 ? p : null;
    });
    await waitFor('plots advancing', async () => (await lastPlotted(page, 'position', 'y position')).t > first.t + 0.5);
    // Commands reach the new server.
    await page.fill('#in-setpoint', '0.25');
    await page.press('#in-setpoint', 'Enter');
    await waitFor('setpoint on the new server', async () => (await api(server, 'api/state')).body.settings.setpoint === 0.25);
    // While the server was gone the browser logged failed connections; nothing else.
    const other = errors.filter((e) => !/ERR_CONNECTION_REFUSED|ERR_EMPTY_RESPONSE|ERR_CONNECTION_RESET|ERR_INCOMPLETE_CHUNKED_ENCODING/.test(e));
    assert.deepEqual(other, []);
    await page.close();
  });
});
