// The tuning tools in headless Chromium against a real server: a recorded run and a dropped
// CSV log in the log viewer (paused, zoom, cursor values, back to live), the step overlay with
// each run's designed response, and the PNG and CSV exports of what is shown.
//
// Run: node --test tests/browser/tools.test.mjs (see harness.mjs for the environment).

import assert from 'node:assert/strict';
import { readFile, writeFile } from 'node:fs/promises';
import path from 'node:path';
import { after, before, describe, it } from 'node:test';

import { OUT_DIR, api, launchBrowser, openDashboard, sleep, startServer, waitFor } from './harness.mjs';

let server, browser, page, errors;
const runs = [];
const state = async () => (await api(server, 'api/state')).body;
const command = (body) => api(server, 'api/commands', { method: 'POST', body });

async function stepRun(to, duration) {
  const res = await api(server, 'api/runs', { method: 'POST', body: { kind: 'step', to, duration } });
  assert.equal(res.status, 201);
  const run = await waitFor(`run ${res.body.id} done`, async () => {
    const r = (await api(server, `api/runs/${res.body.id}`)).body;
    return r.state === 'done' ? r : null;
  }, { timeoutMs: 20000, intervalMs: 200 });
  runs.push(run);
  return run;
}

describe('tuning tools', { timeout: 180000 }, () => {
  before(async () => {
    browser = await launchBrowser();
    server = await startServer({ period: 0.02 });
    ({ page, errors } = await openDashboard(browser.context, server));
    // Identify, then two steps under pole placement with different designs.
    await command([{ identification: true, prbs: { enabled: true, amplitude: 0.5 }, mode: 'pd' },
      { pole_placement: { form: '2dof', zeta: 1, wn: 3 } }]);
    await waitFor('converged', async () => (await state()).status.converged, { timeoutMs: 40000, intervalMs: 300 });
    await command({ prbs: { enabled: false }, identification: false, mode: 'adaptive' });
    await sleep(2000);
    await stepRun(1, 3);
    await command({ pole_placement: { zeta: 0.6, wn: 5 } });
    await sleep(500);
    await stepRun(0, 3);
  });

  after(async () => {
    if (browser) await browser.close();
    if (server) await server.stop();
  });

  it('opens a recorded run in the plots, paused, with zoom and cursor values, and goes back to live', async () => {
    const run = runs[0];
    const row = page.locator(`#runs tr[data-run-id="${run.id}"]`);
    await waitFor('the run listed', () => row.count().then((n) => n === 1));
    await row.locator('button', { hasText: 'view' }).click();
    await waitFor('the viewer', () => page.locator('#viewer-banner').isVisible());
    assert.match(await page.locator('#viewer-label').textContent(), new RegExp(`^Viewing run ${run.id} \\(step\\): ${run.samples} samples`));
    const view = await page.evaluate(() => window.selftune.view);
    assert.equal(view.mode, 'zoomed');
    const shown = await page.evaluate(() => {
      const u = window.selftune.plots.position;
      return { n: u.data[0].length, t0: u.data[0][0], t1: u.data[0][u.data[0].length - 1] };
    });
    assert.equal(shown.n, run.samples, 'every sample of the log drawn');
    // Live samples keep arriving, the viewer does not move.
    await sleep(1000);
    const still = await page.evaluate(() => window.selftune.plots.position.data[0].slice(-1)[0]);
    assert.equal(still, shown.t1);
    // Zoom by dragging, read values under the cursor.
    const box = await page.locator('#plot-position .u-over').boundingBox();
    await page.mouse.move(box.x + box.width * 0.2, box.y + box.height / 2);
    await page.mouse.down();
    await page.mouse.move(box.x + box.width * 0.5, box.y + box.height / 2, { steps: 5 });
    await page.mouse.up();
    const zoomed = await page.evaluate(() => window.selftune.view.x);
    assert.ok(zoomed[0] > shown.t0 && zoomed[1] < shown.t1, `zoomed to ${zoomed}`);
    await page.mouse.move(box.x + box.width * 0.5, box.y + box.height / 2);
    await waitFor('a cursor value', () => page.locator('#plot-position .u-legend .u-series:nth-child(3) .u-value').textContent()
      .then((x) => / rad$/.test(x)));
    await page.screenshot({ path: path.join(OUT_DIR, 'dashboard-log-viewer.png') });
    await page.click('#viewer-back');
    await waitFor('live again', async () => (await page.evaluate(() => window.selftune.view.mode)) === 'live');
    assert.ok(!(await page.locator('#viewer-banner').isVisible()));
    const liveEnd = await page.evaluate(() => window.selftune.plots.position.data[0].slice(-1)[0]);
    assert.ok(Math.abs(liveEnd - (await state()).sample.t) < 1, 'the live end again');
  });

  it('opens a CSV log from a file (as a drop would) and refuses a file that is not a log', async () => {
    const res = await fetch(new URL(`api/runs/${runs[1].id}/log.csv`, server.url));
    const file = path.join(OUT_DIR, 'tools-run.csv');
    await writeFile(file, await res.text());
    await page.setInputFiles('#open-log', file);
    await waitFor('the viewer', () => page.locator('#viewer-label').textContent().then((x) => x.startsWith('Viewing file tools-run.csv')));
    const bad = path.join(OUT_DIR, 'not-a-log.csv');
    await writeFile(bad, 'a,b\n1,2\n');
    await page.setInputFiles('#open-log', bad);
    await waitFor('the refusal', () => page.locator('#tools-message').textContent().then((x) => x === 'not-a-log.csv: not a SelfTune log: the header has no t and y columns'));
    // The drop itself: a DataTransfer with the file, dispatched on the page.
    const text = await readFile(file, 'utf8');
    await page.click('#viewer-back');
    await page.evaluate((csv) => {
      const dt = new DataTransfer();
      dt.items.add(new File([csv], 'dropped.csv', { type: 'text/csv' }));
      document.body.dispatchEvent(new DragEvent('dragover', { dataTransfer: dt, bubbles: true, cancelable: true }));
      document.body.dispatchEvent(new DragEvent('drop', { dataTransfer: dt, bubbles: true, cancelable: true }));
    }, text);
    await waitFor('the dropped log', () => page.locator('#viewer-label').textContent().then((x) => x.startsWith('Viewing file dropped.csv')));
    await page.click('#viewer-back');
  });

  it('overlays recorded steps normalized to their size, each beside its designed response', async () => {
    for (const run of runs) await page.locator(`#runs tr[data-run-id="${run.id}"] input[type=checkbox]`).check();
    await waitFor('the overlay', async () => (await page.locator('#plot-overlay').getAttribute('data-series')) === '4');
    const series = await page.evaluate(() => {
      const u = window.selftune.tools.overlay;
      return u.series.slice(1).map((s, i) => ({ label: s.label, data: u.data[i + 1] }));
    });
    assert.match(series[1].label, /designed \(ζ 1, ωn 3, 2dof\)/);
    assert.match(series[3].label, /designed \(ζ 0.6, ωn 5, 2dof\)/);
    for (const k of [0, 2]) {
      const measured = series[k].data, designed = series[k + 1].data;
      let worst = 0;
      for (let i = 0; i < designed.length; i++) if (measured[i] !== null && designed[i] !== null) worst = Math.max(worst, Math.abs(measured[i] - designed[i]));
      assert.ok(worst < 0.02, `${series[k].label}: ${worst} from its design`);
      assert.ok(Math.abs(measured[measured.length - 1] - 1) < 0.02, 'normalized: ends at 1');
    }
    // The lighter damping overshoots, as designed.
    assert.ok(Math.max(...series[3].data.filter((v) => v !== null)) > 1.05);
    await page.locator(`#runs tr[data-run-id="${runs[0].id}"] input[type=checkbox]`).uncheck();
    await waitFor('one run left', async () => (await page.locator('#plot-overlay').getAttribute('data-series')) === '2');
    const file = path.join(OUT_DIR, 'dashboard-overlay.png');
    await page.locator('#plot-overlay').screenshot({ path: file });
  });

  it('presets: saved on the server, seen by another tab, applied in one click, deleted', async () => {
    const before = (await state()).settings;
    await page.fill('#preset-name', 'lab default');
    await page.click('#f-preset-save button[type=submit]');
    const item = page.locator('#presets li[data-preset="lab default"]');
    await waitFor('the preset listed', () => item.count().then((n) => n === 1));
    assert.match(await item.textContent(), new RegExp(`ζ ${before.pole_placement.zeta}, ωn ${before.pole_placement.wn} rad/s, 2dof`));
    // Another browser tab sees it.
    const other = await openDashboard(browser.context, server);
    await waitFor('the other tab', () => other.page.locator('#presets li[data-preset="lab default"]').count().then((n) => n === 1));
    await other.page.close();
    // Change the tuning, then one click puts it back.
    await command({ pole_placement: { zeta: 2, wn: 1 }, estimator: { lambda: 0.9 } });
    await item.locator('button', { hasText: 'lab default' }).click();
    await waitFor('applied', async () => {
      const s = (await state()).settings;
      return s.pole_placement.zeta === before.pole_placement.zeta && s.pole_placement.wn === before.pole_placement.wn
        && s.estimator.lambda === before.estimator.lambda;
    });
    await waitFor('the answer', () => page.locator('#presets .answer').textContent().then((x) => /^lab default applied/.test(x)));
    assert.equal((await api(server, 'api/presets')).body.presets[0].name, 'lab default');
    await item.locator('button', { hasText: 'delete' }).click();
    await waitFor('deleted', () => item.count().then((n) => n === 0));
    assert.deepEqual((await api(server, 'api/presets')).body.presets, []);
  });

  it('runs an experiment file on the server in virtual time and opens its log; refuses what it must', async () => {
    const file = path.resolve(path.dirname(new URL(import.meta.url).pathname), '../../experiments/adaptive-step.json');
    const doc = JSON.parse(await readFile(file, 'utf8'));
    await page.setInputFiles('#run-experiment', file);
    await waitFor('the experiment in the viewer', () => page.locator('#viewer-label').textContent()
      .then((x) => x.startsWith(`Viewing experiment ${doc.name}: `)), { timeoutMs: 20000 });
    assert.match(await page.locator('#tools-message').textContent(), /ran on the simulator: \d+ samples/);
    const n = await page.evaluate(() => window.selftune.plots.position.data[0].length);
    assert.ok(n > 100, `${n} samples drawn`);
    await page.click('#viewer-back');
    const bad = path.join(OUT_DIR, 'bad-experiment.json');
    await writeFile(bad, '{"duration": 5,');
    await page.setInputFiles('#run-experiment', bad);
    await waitFor('not JSON', () => page.locator('#tools-message').textContent().then((x) => x.startsWith('bad-experiment.json: not JSON')));
    await writeFile(bad, JSON.stringify({ plant: { external: { command: ['sh', '-c', 'true'] } } }));
    await page.setInputFiles('#run-experiment', bad);
    await waitFor('external refused', () => page.locator('#tools-message').textContent().then((x) => /simulator only/.test(x)));
  });

  it('on a rig, asks first, then runs the file in real time as a recorded run and opens it when it ends', async () => {
    // The page's rig branch against the real (simulator) server: the page is told it drives comedi.
    await page.evaluate(() => { window.selftune.tools.driver = () => 'comedi'; });
    const file = path.join(OUT_DIR, 'rig-experiment.json');
    await writeFile(file, JSON.stringify({
      name: 'rig-check', duration: 2, mode: 'pd', plant: { preset: 'lab-servo' },
      events: [{ t: 0.5, setpoint: 0.3 }, { t: 1, plant: { load_torque: 0.01 } }, { t: 1.2, setpoint: 0.1, plant: { load_torque: 0 } }],
    }));
    const dialogs = [];
    const answer = (accept) => (d) => { dialogs.push(d.message()); (accept.shift() ? d.accept() : d.dismiss()); };
    // Declined twice: nothing runs.
    let handler = answer([false, false]);
    page.on('dialog', handler);
    const before = (await api(server, 'api/runs')).body.length;
    await page.setInputFiles('#run-experiment', file);
    await waitFor('not run', () => page.locator('#tools-message').textContent().then((x) => x === 'rig-experiment.json: not run'));
    page.off('dialog', handler);
    assert.equal(dialogs.length, 2);
    assert.match(dialogs[0], /^Run rig-check on the rig \(comedi\) in real time\?/);
    assert.match(dialogs[0], /moves for 2 s: the file's settings first, then 2 events at their times/);
    assert.match(dialogs[0], /simulator plant settings \(plant, events\[1\]\.plant, events\[2\]\.plant\) do not apply to a rig/);
    assert.match(dialogs[1], /on the simulator instead/);
    assert.equal((await api(server, 'api/runs')).body.length, before);
    // Accepted: a recorded run of kind experiment, without the plant, opened when it ends.
    handler = answer([true]);
    page.on('dialog', handler);
    await page.setInputFiles('#run-experiment', file);
    await waitFor('recording', () => page.locator('#tools-message').textContent().then((x) => /recording as run \d+ on the rig/.test(x)));
    page.off('dialog', handler);
    const list = (await api(server, 'api/runs')).body;
    const run = list[list.length - 1];
    assert.equal(run.kind, 'experiment');
    assert.equal(run.request.experiment.plant, undefined);
    assert.deepEqual(run.request.experiment.events, [{ t: 0.5, setpoint: 0.3 }, { t: 1.2, setpoint: 0.1 }]);
    await waitFor('opened when done', () => page.locator('#viewer-label').textContent()
      .then((x) => x.startsWith(`Viewing run ${run.id} (experiment): 101 samples`)), { timeoutMs: 15000 });
    assert.match(await page.locator('#tools-message').textContent(), new RegExp(`^run ${run.id} \\(experiment\\): done, 2/2 events applied`));
    const row = page.locator(`#runs tr[data-run-id="${run.id}"]`);
    assert.match(await row.textContent(), /experiment rig-check, 2 s/);
    assert.match(await row.textContent(), /2\/2 events applied/);
    await page.click('#viewer-back');
    await page.evaluate(() => { window.selftune.tools.driver = () => 'sim'; });
  });

  it('exports the plots as PNG and the visible window as CSV', async () => {
    await page.click('#span button[data-span="10"]');
    await page.click('#pause');
    const [png] = await Promise.all([page.waitForEvent('download'), page.click('#export-png')]);
    assert.match(png.suggestedFilename(), /^selftune-plots-.*\.png$/);
    const pngBytes = await readFile(await png.path());
    assert.equal(pngBytes.subarray(1, 4).toString(), 'PNG');
    assert.ok(pngBytes.length > 20000, `${pngBytes.length} bytes`);
    const [csv] = await Promise.all([page.waitForEvent('download'), page.click('#export-csv')]);
    const text = await readFile(await csv.path(), 'utf8');
    const lines = text.trim().split('\n').filter((l) => !l.startsWith('#'));
    const header = lines[0].split(',');
    assert.ok(header.includes('t') && header.includes('y') && header.includes('b1'));
    const view = await page.evaluate(() => window.selftune.view.x);
    const ts = lines.slice(1).map((l) => Number(l.split(',')[header.indexOf('t')]));
    assert.ok(ts.length >= 490 && ts.length <= 510, `${ts.length} samples in 10 s at 50 Hz`);
    assert.ok(ts[0] >= view[0] - 1e-9 && ts[ts.length - 1] <= view[1] + 1e-9);
    await page.click('#pause');
    assert.deepEqual(errors.filter((e) => !e.includes('status of 4')), []);
  });
});
