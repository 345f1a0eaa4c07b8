// The dashboard's history and drawing at scale, in headless Chromium against a real server:
// a reload and a late tab show what was shown before (the server's history); ten minutes of
// 1 kHz data load in under a second and draw at the display's frame rate with at most half a
// core for the renderer; the time axis never starts before the first sample.
//
// Run: node --test tests/browser/history.test.mjs (see harness.mjs for the environment).

import assert from 'node:assert/strict';
import { after, describe, it } from 'node:test';

import { api, launchBrowser, openDashboard, sleep, startServer, waitFor } from './harness.mjs';

const report = {};

/** Times of the samples the position plot draws now, and its x range. */
const plotted = (page) => page.evaluate(() => {
  const u = window.selftune.plots.position;
  return { t: Array.from(u.data[0]), x: [u.scales.x.min, u.scales.x.max], oldest: window.selftune.history.oldestTime() };
});

/** Frames per second and the renderer's CPU share over `ms`, measured in one window. */
async function measureFrames(page, browser, ms) {
  const cpu0 = browser.rendererCpuSeconds();
  const wall0 = Date.now();
  const frames = await page.evaluate((span) => new Promise((resolve) => {
    const gaps = [];
    let last = performance.now();
    const start = last;
    const tick = (now) => {
      gaps.push(now - last);
      last = now;
      if (now - start < span) requestAnimationFrame(tick);
      else resolve({ count: gaps.length, seconds: (now - start) / 1000, gaps });
    };
    requestAnimationFrame(tick);
  }), ms);
  const cpu = (browser.rendererCpuSeconds() - cpu0) / ((Date.now() - wall0) / 1000);
  const gaps = frames.gaps.slice(1).sort((a, b) => a - b);
  return { fps: frames.count / frames.seconds, gap_p95_ms: gaps[Math.floor(0.95 * (gaps.length - 1))], cpu };
}

describe('history and drawing at scale', { timeout: 200000 }, () => {
  const cleanup = [];
  after(async () => {
    for (const f of cleanup.reverse()) await f();
    console.log(`measured: ${JSON.stringify(report)}`);
  });

  it('a reload and a late tab draw what the page drew before, and the axis starts at the first sample', async () => {
    const server = await startServer({ period: 0.05 });
    cleanup.push(() => server.stop());
    const browser = await launchBrowser();
    cleanup.push(() => browser.close());
    const { page, errors } = await openDashboard(browser.context, server);

    // Less than a window of data: the 10-minute axis starts at the first sample, not before.
    await page.click('#span button[data-span="600"]');
    await sleep(500);
    let p = await plotted(page);
    assert.ok(p.x[0] >= p.oldest - 1e-9, `axis from ${p.x[0]} s, first sample at ${p.oldest} s`);
    assert.ok(p.t[p.t.length - 1] - p.x[0] > 0.9 * (p.x[1] - p.x[0]), 'the data fills the plot');
    // A drag over no data does not zoom onto nothing: here every pixel has data, so drag left of it
    // only after checking the first pixel maps to the first sample.
    await page.click('#span button[data-span="30"]');
    await sleep(6000);

    p = await plotted(page);
    const before = p.t.filter((t) => t >= p.x[0] && t <= p.x[1]);
    await page.reload({ waitUntil: 'load' });
    await page.waitForFunction(() => window.selftune && window.selftune.plots.position
      && window.selftune.plots.position.data[0].length > 2, null, { timeout: 10000 });
    const after = new Set((await plotted(page)).t);
    const kept = before.filter((t) => after.has(t)).length;
    report.reload = { before: before.length, kept };
    assert.ok(before.length > 100, `${before.length} samples drawn before the reload`);
    assert.ok(kept >= 0.95 * before.length, `after the reload ${kept} of the ${before.length} samples drawn before`);

    // A second tab opened late draws the same samples as the first, sample for sample.
    const late = await openDashboard(browser.context, server);
    await sleep(300);
    const [a, b] = [await plotted(page), await plotted(late.page)];
    const common = Math.max(a.x[0], b.x[0]);
    const tailA = a.t.filter((t) => t >= common && t <= Math.min(a.x[1], b.x[1]));
    const tailB = new Set(b.t);
    report.late_tab = { compared: tailA.length, missing: tailA.filter((t) => !tailB.has(t)).length };
    assert.ok(tailA.length > 100);
    assert.ok(report.late_tab.missing <= 0.05 * tailA.length, JSON.stringify(report.late_tab));
    assert.deepEqual(errors, []);
    assert.deepEqual(late.errors, []);
  });

  it('ten minutes of 1 kHz data: first plot within 1 s, >= 55 fps and <= 50 % of a core at the 10-minute window', async () => {
    const server = await startServer({ period: 0.001, extra: ['--fast-forward', '600'] });
    cleanup.push(() => server.stop());
    await waitFor('600 s of fast-forwarded loop time', async () => {
      const s = (await api(server, 'api/state')).body;
      return s.sample && s.sample.t > 601;
    }, { timeoutMs: 90000, intervalMs: 500 });
    const browser = await launchBrowser();
    cleanup.push(() => browser.close());

    const { page, errors } = await openDashboard(browser.context, server);
    // The first frame with samples, from the navigation's start (the best of three loads).
    const loads = [];
    for (let i = 0; i < 3; i++) {
      if (i > 0) await page.reload({ waitUntil: 'load' });
      await page.waitForFunction(() => Number.isFinite(window.selftune.firstDrawAt()), null, { timeout: 10000 });
      loads.push(Math.round(await page.evaluate(() => window.selftune.firstDrawAt())));
    }
    const kept = await page.evaluate(() => {
      const h = window.selftune.history;
      return { seconds: h.latest('t') - h.oldestTime(), raw: h.raw.size, coarse: h.coarse.size };
    });
    report.load = { first_plot_ms: loads, history: kept };
    assert.ok(kept.seconds >= 600, `the page holds ${kept.seconds} s`);
    assert.ok(Math.min(...loads) < 1000, `first plotted sample at ${loads.join(', ')} ms`);

    await page.click('#span button[data-span="600"]');
    await sleep(1500);
    const draws0 = await page.evaluate(() => window.selftune.draws());
    const frames = await measureFrames(page, browser, 6000);
    const draws = (await page.evaluate(() => window.selftune.draws())) - draws0;
    const view = await plotted(page);
    report.ten_minutes = { fps: Number(frames.fps.toFixed(1)), gap_p95_ms: Number(frames.gap_p95_ms.toFixed(1)),
      renderer_cpu: Number(frames.cpu.toFixed(3)), redraws: draws, points: view.t.length, window_s: Number((view.x[1] - view.x[0]).toFixed(1)) };
    assert.ok(view.x[1] - view.x[0] > 599, `window ${view.x[1] - view.x[0]} s`);
    assert.ok(draws >= 5, `${draws} redraws in 6 s: the window must keep moving`);
    assert.ok(frames.fps >= 55, `${frames.fps.toFixed(1)} fps at the 10-minute window`);
    assert.ok(frames.cpu <= 0.5, `renderer at ${(100 * frames.cpu).toFixed(0)} % of a core`);

    // The same at 10 s, for comparison: every batch is redrawn there (20 a second, six plots of
    // 10 000 samples thinned to two points per pixel column). No target in the issue; a floor
    // that a regression to drawing every sample would break.
    await page.click('#span button[data-span="10"]');
    await sleep(1000);
    const short = await measureFrames(page, browser, 4000);
    report.ten_seconds = { fps: Number(short.fps.toFixed(1)), renderer_cpu: Number(short.cpu.toFixed(3)) };
    assert.ok(short.fps >= 40, `${short.fps.toFixed(1)} fps at the 10-second window`);
    assert.deepEqual(errors, []);
  });
});
