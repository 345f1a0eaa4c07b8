// The dashboard's clarity and layout, in headless Chromium against a real server: numbers
// without rounding noise, step results with their context, what "Clear fault" did, the
// model badge, the z-plane's fit, run buttons while a run records, the keyboard, and plots
// that stay in view on a laptop, a tablet and a phone.
//
// Run: node --test tests/browser/clarity.test.mjs (see harness.mjs for the environment).

import assert from 'node:assert/strict';
import path from 'node:path';
import { after, before, describe, it } from 'node:test';

import { OUT_DIR, api, launchBrowser, openDashboard, sleep, startServer, waitFor } from './harness.mjs';

let server, browser, page, errors;
const state = async () => (await api(server, 'api/state')).body;
const command = (body) => api(server, 'api/commands', { method: 'POST', body });

/** Is the element's box (partly) inside the viewport? */
const inView = (selector) => page.evaluate((sel) => {
  const r = document.querySelector(sel).getBoundingClientRect();
  return r.bottom > 0 && r.top < innerHeight && r.height > 0;
}, selector);

describe('clarity and layout', { timeout: 180000 }, () => {
  before(async () => {
    browser = await launchBrowser();
    server = await startServer({ period: 0.05 });
    ({ page, errors } = await openDashboard(browser.context, server));
  });

  after(async () => {
    if (browser) await browser.close();
    if (server) await server.stop();
  });

  it('formats numbers without rounding noise, and axis ticks that differ', async () => {
    const r = await page.evaluate(async () => {
      const { fmt, tickLabels } = await import('./js/plots.js');
      return {
        noise: fmt(3.5527e-15, 'V'), tiny: fmt(8.1175e-136, 'V'), negZero: fmt(-0), small: fmt(2.5e-5, 'rad'),
        normal: fmt(0.123456789, 'rad'), big: fmt(1234567), ticks: tickLabels(null, [-0.0004, -0.0002, 0, 0.0002, 0.0004]),
        ticksMid: tickLabels(null, [-0.5, 0, 0.5, 1]), ticksFine: tickLabels(null, [0.9, 0.95, 1, 1.05]),
        ticksQuarter: tickLabels(null, [0, 0.25, 0.5, 0.75]), ticksWhole: tickLabels(null, [0, 2, 4]),
      };
    });
    assert.equal(r.noise, '0 V');
    assert.equal(r.tiny, '0 V');
    assert.equal(r.negZero, '0');
    assert.equal(r.small, '2.5e-5 rad');
    assert.equal(r.normal, '0.12346 rad');
    assert.equal(r.big, '1.2346e+6');
    assert.equal(new Set(r.ticks).size, r.ticks.length, `ticks ${r.ticks}`);
    assert.ok(!r.ticks.some((t) => t.startsWith('-0') && Number(t) === 0), `ticks ${r.ticks}`);
    assert.deepEqual(r.ticksMid, ['-0.5', '0.0', '0.5', '1.0']);
    assert.deepEqual(r.ticksFine, ['0.90', '0.95', '1.00', '1.05']);
    assert.deepEqual(r.ticksQuarter, ['0.00', '0.25', '0.50', '0.75']);
    assert.deepEqual(r.ticksWhole, ['0', '2', '4']);
    // On the page: the status card's numbers carry no e-15 noise.
    const texts = await page.locator('.kv dd, #estimates td').allTextContents();
    assert.ok(!texts.some((t) => /e-(1[3-9]|[2-9]\d|\d{3})/.test(t)), texts.join(' | '));
  });

  it('a and b estimates in plots of their own', async () => {
    const labels = await page.evaluate(() => ['estimates', 'estimates-b'].map((id) => window.selftune.plots[id].series.slice(1).map((s) => s.label)));
    assert.ok(labels[0].every((l) => l.startsWith('a')), labels[0].join());
    assert.ok(labels[1].every((l) => l.startsWith('b')), labels[1].join());
    assert.ok(labels[0].includes('a1') && labels[1].includes('b1'));
  });

  it('"Clear fault" says what happened: no fault, a fault that stays, a fault cleared', async () => {
    const answer = page.locator('#stop-answer');
    await page.click('#clear-fault');
    await waitFor('no fault', () => answer.textContent().then((x) => x === 'there was no fault to clear'));
    await command({ inject: { sensor: 'read_error' } });
    await waitFor('the fault shown', () => page.locator('#badge-health').textContent().then((x) => x.startsWith('FAULT')));
    await page.click('#clear-fault');
    await waitFor('still there', () => answer.textContent().then((x) => x.startsWith('the fault is still there: sensor_read')));
    assert.match(await page.locator('#badge-health').textContent(), /^FAULT/);
    await command({ inject: { sensor: 'none' } });
    await page.click('#clear-fault');
    await waitFor('cleared', () => answer.textContent().then((x) => x === 'fault (sensor_read) cleared; still stopped: Resume, then choose a mode'));
    await waitFor('the badge follows', () => page.locator('#badge-health').textContent().then((x) => x === 'running'));
    await command({ resume: true });
  });

  it('the model badge shows identification, then how long it has converged and how sure', async () => {
    const badge = page.locator('#badge-model');
    assert.equal(await badge.textContent(), 'model not identified');
    await command([{ reset_estimator: true }, { identification: true, prbs: { enabled: true, amplitude: 0.5 }, mode: 'pd' }]);
    await waitFor('identifying', () => badge.textContent().then((x) => x.startsWith('identifying')));
    const text = await waitFor('converged', () => badge.textContent().then((x) => (/^converged \d+ s ago · b ± [\d.]+ %$/.test(x) ? x : null)),
      { timeoutMs: 40000, intervalMs: 250 });
    const spread = Number(/± ([\d.]+) %/.exec(text)[1]);
    assert.ok(spread > 0 && spread < 20, text);
    assert.equal(await badge.getAttribute('data-state'), 'ok');
  });

  it('z-plane: fit zooms onto the dominant poles near z = 1; closed-loop poles only while pole placement runs', async () => {
    const zp = page.locator('#zplane');
    assert.equal(await zp.getAttribute('data-closed-loop-poles'), '0');  // the PD runs
    assert.match(await page.locator('#zplane-text').textContent(), /closed-loop poles: not shown \(the pd controller is running/);
    await page.click('#zplane-fit');
    const [cx, , half] = JSON.parse(await zp.getAttribute('data-window'));
    // The plant poles at 1 and 0.9 (Ts 0.05 s): a window of a few tenths around them, not the unit disc.
    assert.ok(half < 0.2, `half-width ${half}`);
    assert.ok(cx > 0.8 && cx < 1.1, `centre ${cx}`);
    await command({ mode: 'adaptive' });
    await waitFor('closed-loop poles drawn', async () => Number(await zp.getAttribute('data-closed-loop-poles')) > 0);
    await page.click('#zplane-fit');
  });

  it('step results give the start, a PRBS warning, no overshoot for a step within the noise, and settling spelled out', async () => {
    const runStep = async (delta, duration) => {
      const res = await api(server, 'api/runs', { method: 'POST', body: { kind: 'step', to: (await state()).settings.setpoint + delta, duration } });
      assert.equal(res.status, 201, JSON.stringify(res.body));
      return res.body.id;
    };
    const finished = async (id) => {
      const row = page.locator(`#runs tr[data-run-id="${id}"]`);
      await waitFor(`run ${id} done`, () => row.getAttribute('data-state').then((x) => x === 'done'), { timeoutMs: 15000 });
      return row.textContent();
    };
    // A noisy sensor (10 mrad) on a settled PD loop: a 10 mrad step is within the noise.
    await command({ prbs: { enabled: false }, identification: false, mode: 'pd', plant: { noise_std: 0.01 } });
    await sleep(2000);
    const small = await runStep(0.01, 2);
    // One run at a time: the buttons say so while it records.
    await waitFor('run buttons disabled', () => page.locator('#f-run-step button[type=submit]').isDisabled());
    assert.ok(await page.locator('#f-run-prbs button[type=submit]').isDisabled());
    assert.match(await page.locator('#f-run-step button[type=submit]').getAttribute('title'), /one run at a time/);
    const smallText = await finished(small);
    assert.match(smallText, /step -?[\d.e-]+ → [\d.e-]+ rad/);
    assert.match(smallText, /overshoot not reported: the step \([\d.e-]+ rad\) is less than 5 × the noise \(0\.0\d+ rad\)/);
    await waitFor('buttons enabled again', async () => !(await page.locator('#f-run-step button[type=submit]').isDisabled()));
    // With the PRBS on, a warning; without noise and PRBS, the figures, settling spelled out.
    await command({ plant: { noise_std: 0 }, prbs: { enabled: true, amplitude: 0.5 } });
    const withPrbs = await finished(await runStep(1, 2));
    assert.match(withPrbs, /warning: the PRBS was on/);
    await command({ prbs: { enabled: false } });
    await sleep(3000);
    const plain = await finished(await runStep(1, 0.5));
    assert.match(plain, /overshoot [\d.]+ %/);
    assert.match(plain, /settling: did not settle within the run \(2 % band\)/);  // 0.5 s is too short
    assert.ok(!/PRBS was on/.test(plain), plain);
  });

  it('keys: P pauses and resumes, 1-4 choose the window, not while typing', async () => {
    await page.locator('body').click({ position: { x: 5, y: 300 } }).catch(() => {});
    await page.keyboard.press('p');
    assert.equal(await page.evaluate(() => window.selftune.view.mode), 'paused');
    await page.keyboard.press('p');
    assert.equal(await page.evaluate(() => window.selftune.view.mode), 'live');
    await page.keyboard.press('4');
    assert.equal(await page.evaluate(() => window.selftune.view.span), 600);
    await page.keyboard.press('1');
    assert.equal(await page.evaluate(() => window.selftune.view.span), 10);
    await page.focus('#in-zeta');
    await page.keyboard.press('3');
    assert.equal(await page.evaluate(() => window.selftune.view.span), 10, 'a digit typed in a field is not a shortcut');
    // Esc in a field is STOP too.
    await page.press('#in-zeta', 'Escape');
    await waitFor('stopped', async () => Boolean((await state()).stopped));
    await command({ resume: true });
  });

  it('the plots stay in view while the controls and the runs table are used: laptop, tablet, phone', async (t) => {
    for (const [name, viewport] of [['laptop', { width: 1400, height: 1000 }], ['tablet', { width: 820, height: 1180 }], ['phone', { width: 390, height: 844 }]]) {
      await page.setViewportSize(viewport);
      await sleep(400);
      const header = await page.evaluate(() => document.querySelector('header.top').getBoundingClientRect().height);
      for (const target of ['#runs', '#f-pp', '#zplane']) {
        await page.locator(target).scrollIntoViewIfNeeded();
        await sleep(100);
        assert.ok(await inView(target), `${name}: ${target} in view`);
        assert.ok(await inView('#plot-position canvas'), `${name}: the position plot in view with ${target}`);
      }
      const width = await page.evaluate(() => [document.documentElement.scrollWidth, innerWidth]);
      assert.ok(width[0] <= width[1], `${name}: ${width[0]} px wide in ${width[1]}`);
      if (name === 'phone') {
        const file = path.join(OUT_DIR, 'dashboard-phone.png');
        await page.screenshot({ path: file });
        t.diagnostic(`screenshot: ${file}`);
        assert.ok(header <= 0.1 * viewport.height, `phone header ${header} px of ${viewport.height}`);
      }
      t.diagnostic(`${name}: header ${Math.round(header)} px`);
    }
    await page.setViewportSize({ width: 1440, height: 1000 });
    assert.deepEqual(errors.filter((e) => !e.includes('status of 4')), []);
  });
});
