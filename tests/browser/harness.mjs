// Browser-test harness: a real `selftune serve` on the simulator, Debian's Chromium driven
// headless by playwright-core (resolved from web/node_modules), and small helpers.
//
// Environment: SELFTUNE_BINARY (the selftune executable), SELFTUNE_WEB_DIR (web/, with
// node_modules installed), SELFTUNE_TEST_OUTPUT (where the screenshot goes), CHROMIUM
// (default /usr/bin/chromium).

import './node-check.cjs';  // first: one line, not a stack, when this Node.js is too old
import { spawn } from 'node:child_process';
import { existsSync, readFileSync, readdirSync } from 'node:fs';
import { mkdtemp, rm } from 'node:fs/promises';
import { createRequire } from 'node:module';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

const here = path.dirname(fileURLToPath(import.meta.url));
export const WEB_DIR = process.env.SELFTUNE_WEB_DIR || path.resolve(here, '../../web');
export const BINARY = process.env.SELFTUNE_BINARY || path.resolve(here, '../../build/release/selftune');
export const OUT_DIR = process.env.SELFTUNE_TEST_OUTPUT || os.tmpdir();
export const CHROMIUM = process.env.CHROMIUM || '/usr/bin/chromium';

const require = createRequire(path.join(WEB_DIR, 'package.json'));
const { chromium } = require('playwright-core');

export const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

/** Polls fn until it returns a truthy value; throws with `what` after timeoutMs. */
export async function waitFor(what, fn, { timeoutMs = 10000, intervalMs = 100 } = {}) {
  const deadline = Date.now() + timeoutMs;
  let last;
  for (;;) {
    try {
      last = await fn();
      if (last) return last;
    } catch (e) { last = e; }
    if (Date.now() > deadline) throw new Error(`timed out after ${timeoutMs} ms waiting for ${what} (last: ${last instanceof Error ? last.message : JSON.stringify(last)})`);
    await sleep(intervalMs);
  }
}

/**
 * Starts `selftune serve` on the simulator; resolves once its banner names the address.
 * Options: port (0 = a free one), token, period (s), logDir (a new temp folder by default),
 * webDir (the dashboard's files by default).
 */
export async function startServer({ port = 0, token = '', period = 0.01, logDir = '', webDir = WEB_DIR, extra = [] } = {}) {
  if (!existsSync(BINARY)) throw new Error(`selftune binary not found: ${BINARY} (set SELFTUNE_BINARY)`);
  const ownLogDir = !logDir;
  if (ownLogDir) logDir = await mkdtemp(path.join(os.tmpdir(), 'selftune-browser-logs-'));
  // Missed deadlines do not fault the loop here: on a busy machine they happen, and the
  // latched STOP of a fault would change what a test compares (the C++ tests cover it).
  const args = ['serve', '--port', String(port), '--no-realtime', '--period', String(period), '--max-overruns', '1000000',
    '--log-dir', logDir, '--web-dir', webDir, ...(token ? ['--token', token] : []), ...extra];
  const proc = spawn(BINARY, args, { stdio: ['ignore', 'pipe', 'pipe'] });
  let output = '';
  const url = await new Promise((resolve, reject) => {
    const timer = setTimeout(() => reject(new Error(`no banner from selftune serve within 10 s:\n${output}`)), 10000);
    const onData = (chunk) => {
      output += chunk;
      const m = /serving (http:\/\/[^\s]+\/)/.exec(output);
      if (m) { clearTimeout(timer); resolve(m[1]); }
    };
    proc.stdout.setEncoding('utf8').on('data', onData);
    proc.stderr.setEncoding('utf8').on('data', onData);
    proc.on('exit', (code) => { clearTimeout(timer); reject(new Error(`selftune serve exited (${code}):\n${output}`)); });
  });
  const exited = new Promise((resolve) => proc.on('exit', (code, signal) => resolve({ code, signal })));
  return {
    url, logDir, proc, exited,
    port: Number(new URL(url).port),
    output: () => output,
    /** SIGTERM and wait for the exit (SIGKILL after 5 s). */
    async stop({ keepLogs = false } = {}) {
      if (proc.exitCode === null && proc.signalCode === null) {
        proc.kill('SIGTERM');
        const killer = setTimeout(() => proc.kill('SIGKILL'), 5000);
        await exited;
        clearTimeout(killer);
      }
      if (ownLogDir && !keepLogs) await rm(logDir, { recursive: true, force: true });
      return exited;
    },
  };
}

/** JSON request to a server; resolves to {status, body}. */
export async function api(server, pathName, { method = 'GET', body, token } = {}) {
  const headers = {};
  if (body !== undefined) headers['Content-Type'] = 'application/json';
  if (token) headers.Authorization = `Bearer ${token}`;
  const res = await fetch(new URL(pathName, server.url), { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  const text = await res.text();
  let json = null;
  try { json = JSON.parse(text); } catch { json = text; }
  return { status: res.status, body: json };
}

/** Chromium headless with a fresh profile. */
export async function launchBrowser({ viewport = { width: 1440, height: 1000 } } = {}) {
  await waitFor(`${CHROMIUM} to be installed`, () => existsSync(CHROMIUM), { timeoutMs: 120000, intervalMs: 1000 });
  const userDataDir = await mkdtemp(path.join(os.tmpdir(), 'selftune-chromium-'));
  const context = await chromium.launchPersistentContext(userDataDir, {
    executablePath: CHROMIUM,
    headless: true,
    viewport,
    acceptDownloads: true,
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync'],
  });
  return {
    context,
    userDataDir,
    /** CPU seconds used so far by this browser's renderer processes (the pages' own work). */
    rendererCpuSeconds: () => rendererCpuSeconds(userDataDir),
    async close() {
      await context.close().catch(() => {});
      await rm(userDataDir, { recursive: true, force: true });
    },
  };
}

/** Processes as {pid, ppid, cpu (s), cmdline}, from /proc. */
function processes() {
  const out = [];
  for (const name of readdirSync('/proc')) {
    if (!/^\d+$/.test(name)) continue;
    try {
      const stat = readFileSync(`/proc/${name}/stat`, 'utf8');
      const fields = stat.slice(stat.lastIndexOf(')') + 2).split(' ');  // after "pid (comm) "
      const cmdline = readFileSync(`/proc/${name}/cmdline`, 'utf8').split('\0').join(' ');
      // utime and stime are fields 14 and 15 of stat, in clock ticks (100 a second on Linux).
      out.push({ pid: Number(name), ppid: Number(fields[1]), cpu: (Number(fields[11]) + Number(fields[12])) / 100, cmdline });
    } catch { /* it ended meanwhile */ }
  }
  return out;
}

function rendererCpuSeconds(userDataDir) {
  const all = processes();
  const root = all.find((p) => p.cmdline.includes(`--user-data-dir=${userDataDir}`) && !p.cmdline.includes('--type='));
  if (!root) throw new Error(`no Chromium process with --user-data-dir=${userDataDir}`);
  const children = new Map();
  for (const p of all) children.set(p.ppid, [...(children.get(p.ppid) || []), p]);
  let cpu = 0;
  const walk = (pid) => {
    for (const c of children.get(pid) || []) {
      if (c.cmdline.includes('--type=renderer')) cpu += c.cpu;
      walk(c.pid);
    }
  };
  walk(root.pid);
  return cpu;
}

/** Collects console errors and uncaught exceptions of a page. */
export function watchConsole(page) {
  const errors = [];
  page.on('console', (msg) => { if (msg.type() === 'error') errors.push(`console: ${msg.text()}`); });
  page.on('pageerror', (err) => errors.push(`pageerror: ${err.message}`));
  return errors;
}

/** Opens the dashboard and waits until samples are being drawn. */
export async function openDashboard(context, server) {
  const page = await context.newPage();
  const errors = watchConsole(page);
  await page.goto(server.url, { waitUntil: 'load' });
  await page.waitForFunction(() => window.selftune && window.selftune.plots.position
    && window.selftune.plots.position.data[0].length > 2, null, { timeout: 10000 });
  return { page, errors };
}

/** The last value of a plotted series (by label) of a plot, and the plotted time. */
export function lastPlotted(page, plotId, label) {
  return page.evaluate(([id, lab]) => {
    const u = window.selftune.plots[id];
    const k = u.series.findIndex((s) => s.label === lab);
    const x = u.data[0];
    return { t: x[x.length - 1], v: k > 0 ? u.data[k][u.data[k].length - 1] : undefined, n: x.length };
  }, [plotId, label]);
}
