// focusd's web console: plain browser JavaScript, no dependencies, served by the daemon.
// Everything it shows comes from the REST API (the token, when the daemon asks for one, is
// kept in this tab's sessionStorage and sent as a bearer header, never in a URL).
'use strict';

const $ = (id) => document.getElementById(id);
const TOKEN_KEY = 'focusd.token';
const FINAL = new Set(['done', 'failed', 'cancelled']);
const PAGE = 10;

// ---------------------------------------------------------------- API access

let authPrompt = null;

/** fetch() against the daemon, with the token; a 401 asks for the token once and retries. */
async function api(path, opts = {}) {
  const headers = Object.assign({}, opts.headers || {});
  const token = sessionStorage.getItem(TOKEN_KEY);
  if (token) headers.Authorization = 'Bearer ' + token;
  const resp = await fetch(path, Object.assign({}, opts, { headers }));
  if (resp.status === 401 && !opts.noRetry) {
    await askToken(token ? 'that token was refused' : '');
    return api(path, Object.assign({}, opts, { noRetry: true }));
  }
  return resp;
}

/** The API's error message (its JSON body), or the status line. */
async function errorOf(resp) {
  try {
    const body = await resp.json();
    if (body && body.error) return body.error;
  } catch (_) { /* not JSON */ }
  return { status: resp.status, message: resp.status + ' ' + resp.statusText };
}

async function getJson(path) {
  const resp = await api(path);
  if (!resp.ok) throw new Error((await errorOf(resp)).message);
  return resp.json();
}

/** The bearer token dialog: resolves once a token is entered. */
function askToken(why) {
  if (authPrompt) return authPrompt;
  authPrompt = new Promise((resolve) => {
    const dlg = $('auth');
    $('auth-error').textContent = why || '';
    $('auth-token').value = '';
    // Submitted, or dismissed (Esc): either way the waiting requests go on (a dismissed
    // prompt leaves them to fail with the API's 401), and the next 401 asks again.
    const finish = (submitted) => {
      $('auth-form').removeEventListener('submit', onSubmit);
      dlg.removeEventListener('close', onClose);
      if (dlg.open) dlg.close();
      authPrompt = null;
      resolve();
      // What failed for want of the token is read again with it.
      if (submitted) setTimeout(() => { refreshDevice(); route(); }, 0);
    };
    const onSubmit = (ev) => {
      ev.preventDefault();
      sessionStorage.setItem(TOKEN_KEY, $('auth-token').value.trim());
      finish(true);
    };
    // A `close` event queued by an earlier prompt's close() can arrive after this prompt has
    // opened the dialog again: only a dialog that is really closed ends this one.
    const onClose = () => { if (!dlg.open) finish(false); };
    $('auth-form').addEventListener('submit', onSubmit);
    dlg.addEventListener('close', onClose);
    if (!dlg.open) dlg.showModal();
  });
  return authPrompt;
}

async function blobUrl(path) {
  const resp = await api(path);
  if (!resp.ok) throw new Error((await errorOf(resp)).message);
  return URL.createObjectURL(await resp.blob());
}

function loadImage(url) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error('image did not decode'));
    img.src = url;
  });
}

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === 'class') e.className = v;
    // Through the CSSOM: the page's policy refuses inline style attributes.
    else if (k === 'style') e.style.cssText = v;
    else if (k.startsWith('on')) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : String(c));
  return e;
}

const fmt = (v, digits = 3) => (typeof v === 'number' ? Number(v.toFixed(digits)).toString() : '–');

// ---------------------------------------------------------------- events (SSE over fetch)

const listeners = [];
let eventsUp = false;

/** GET /v1/events read as a stream (EventSource cannot send the token); reconnects. */
async function followEvents() {
  let backoff = 500;
  for (;;) {
    try {
      const resp = await api('/v1/events', { headers: { Accept: 'text/event-stream' } });
      if (!resp.ok || !resp.body) throw new Error('events: ' + resp.status);
      setLink(true);
      backoff = 500;
      // Events sent while the stream was down are gone: read the state again.
      resync();
      const reader = resp.body.getReader();
      const dec = new TextDecoder();
      let buf = '';
      let event = 'message';
      let data = [];
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buf += dec.decode(value, { stream: true });
        let nl;
        while ((nl = buf.indexOf('\n')) >= 0) {
          const line = buf.slice(0, nl).replace(/\r$/, '');
          buf = buf.slice(nl + 1);
          if (line === '') {
            if (data.length) dispatch(event, data.join('\n'));
            event = 'message';
            data = [];
          } else if (line.startsWith('event:')) {
            event = line.slice(6).trim();
          } else if (line.startsWith('data:')) {
            data.push(line.slice(5).replace(/^ /, ''));
          }
        }
      }
    } catch (e) {
      console.warn('event stream:', e.message);
    }
    setLink(false);
    await new Promise((r) => setTimeout(r, backoff));
    backoff = Math.min(backoff * 2, 10000);
  }
}

function resync() {
  refreshList();
  if (currentView === 'capture' && shownCapture) {
    shownFinal = null;
    openCapture(shownCapture);
  }
}

function dispatch(event, text) {
  let payload;
  try { payload = JSON.parse(text); } catch (_) { return; }
  for (const f of listeners) f(event, payload);
}

function setLink(up) {
  eventsUp = up;
  const l = $('link');
  l.textContent = up ? 'events: live' : 'events: reconnecting';
  l.className = 'pill ' + (up ? 'on' : 'off');
}

// ---------------------------------------------------------------- devices and preview

let capturing = false;
const acquiring = new Set();

/** Rows of [label, value] into a two-column table. */
function kvRows(table, pairs) {
  table.replaceChildren();
  for (const [k, v] of pairs) {
    if (v === undefined) continue;
    table.append(el('tr', {}, el('td', {}, k), el('td', {}, v === null ? '–' : String(v))));
  }
}

function servoRows(servo) {
  const st = (servo && servo.last_status) || {};
  const ctl = (servo && servo.controller) || {};
  const flags = ['moving', 'homing', 'stalled', 'homing_failed'].filter((f) => st[f]);
  return [
    ['link', servo && servo.link],
    ['homed', st.homed === undefined ? undefined : st.homed ? 'yes' : 'no'],
    ['lens position', st.lens_position_steps === undefined ? undefined : st.lens_position_steps + ' steps'],
    ['target', st.target_steps === undefined ? undefined : st.target_steps + ' steps'],
    ['state', flags.length ? flags.join(', ') : st.homed === undefined ? undefined : 'idle'],
    ['range', ctl.max_position_steps === undefined ? undefined : ctl.min_position_steps + ' … ' + ctl.max_position_steps + ' steps'],
    ['firmware', Array.isArray(ctl.firmware_version) ? ctl.firmware_version.join('.') : undefined],
    ['last error', servo && servo.last_error ? JSON.stringify(servo.last_error) : undefined],
  ];
}

function cameraRows(camera) {
  const s = (camera && camera.settings) || {};
  const n = (camera && camera.stats) || {};
  const rows = [
    ['connected', camera ? (camera.connected ? 'yes' : 'no') : undefined],
    ['model', s.model === undefined ? undefined : [s.vendor, s.model].filter(Boolean).join(' ')],
    ['device', s.device_id === undefined ? undefined : s.device_id + (s.address ? ' at ' + s.address : '')],
    ['pixels', s.roi ? s.roi.width + '×' + s.roi.height + ' ' + (s.pixel_format || '') : undefined],
    ['exposure', s.exposure_us === undefined ? undefined : fmt(s.exposure_us / 1000, 2) + ' ms'],
    ['gain', s.gain_db === undefined ? undefined : fmt(s.gain_db, 1) + ' dB'],
    ['trigger', s.trigger],
  ];
  for (const [k, v] of Object.entries(n)) rows.push([k.replace(/_/g, ' '), v]);
  return rows;
}

async function refreshDevice() {
  if (authPrompt) return; // asked for the token already
  try {
    const d = await getJson('/v1/device');
    const r = $('ready');
    r.textContent = d.ready ? 'ready' : 'not ready';
    r.className = 'pill ' + (d.ready ? 'on' : 'off');
    kvRows($('servo-table'), servoRows(d.servo));
    kvRows($('camera-table'), cameraRows(d.camera));
  } catch (e) {
    $('ready').textContent = 'unreachable';
    $('ready').className = 'pill off';
  }
}

let previewBusy = false;

async function takePreview() {
  if (previewBusy) return;
  previewBusy = true;
  const note = $('preview-note');
  try {
    const resp = await api('/v1/device/preview.jpg?max_width=480');
    if (resp.ok) {
      const img = $('preview-img');
      const old = img.src;
      img.src = URL.createObjectURL(await resp.blob());
      if (old.startsWith('blob:')) URL.revokeObjectURL(old);
      note.textContent = 'taken ' + new Date().toLocaleTimeString();
    } else {
      note.textContent = (await errorOf(resp)).message;
    }
  } catch (e) {
    note.textContent = e.message;
  } finally {
    previewBusy = false;
  }
}

function livePreviewLoop() {
  setTimeout(async () => {
    if ($('preview-live').checked && !capturing && !document.hidden && currentView === 'home') {
      await takePreview();
    }
    livePreviewLoop();
  }, 2000);
}

// ---------------------------------------------------------------- trigger form

function clearFieldErrors(form) {
  for (const e of form.querySelectorAll('.err[data-for]')) e.textContent = '';
  for (const e of form.querySelectorAll('.invalid')) e.classList.remove('invalid');
  $('trigger-error').textContent = '';
}

/** The form's input for an API field path (`outputs[1]`, `reconstruct.params.x` → its root). */
function fieldSlot(form, field) {
  const root = String(field || '').split(/[.[]/)[0];
  return form.querySelector('.err[data-for="' + root + '"]');
}

/** The fields the browser could not read as numbers (a typo such as `1e`): named, not dropped. */
function unreadable(form) {
  return ['frames', 'focus_near_m', 'focus_far_m']
    .filter((n) => form.querySelector('[name="' + n + '"]').validity.badInput);
}

function triggerBody(form) {
  const body = {};
  const fd = new FormData(form);
  for (const name of ['frames', 'focus_near_m', 'focus_far_m']) {
    const v = String(fd.get(name) || '').trim();
    // Sent as typed: the API checks it and says what is wrong, at the field.
    if (v !== '') body[name] = Number.isFinite(Number(v)) ? Number(v) : v;
  }
  for (const name of ['spacing', 'method']) {
    const v = String(fd.get(name) || '');
    if (v) body[name] = v;
  }
  const classes = String(fd.get('targets') || '').split(',').map((s) => s.trim()).filter(Boolean);
  if (classes.length) body.targets = classes;
  body.outputs = fd.getAll('outputs').map(String);
  return body;
}

async function submitTrigger(ev) {
  ev.preventDefault();
  const form = $('trigger-form');
  clearFieldErrors(form);
  $('trigger-note').textContent = '';
  const bad = unreadable(form);
  if (bad.length) {
    for (const n of bad) {
      fieldSlot(form, n).textContent = 'not a number';
      form.querySelector('[name="' + n + '"]').classList.add('invalid');
    }
    return;
  }
  const button = $('trigger-submit');
  button.disabled = true;
  try {
    const resp = await api('/v1/captures', {
      method: 'POST',
      headers: { 'Content-Type': 'application/json' },
      body: JSON.stringify(triggerBody(form)),
    });
    const body = await resp.json().catch(() => null);
    if (resp.ok && body) {
      $('trigger-note').textContent = 'capture ' + body.id + ' ' + body.state +
        (body.warning ? ' (' + body.warning + ')' : '');
      await refreshList();
    } else {
      const err = (body && body.error) || { message: resp.status + ' ' + resp.statusText };
      const slot = fieldSlot(form, err.field);
      if (slot) {
        slot.textContent = err.message;
        const input = form.querySelector('[name="' + slot.dataset.for + '"]');
        if (input) input.classList.add('invalid');
      } else {
        $('trigger-error').textContent = err.message;
      }
    }
  } catch (e) {
    $('trigger-error').textContent = e.message;
  } finally {
    button.disabled = false;
  }
}

// ---------------------------------------------------------------- capture list

let pageBefore = null;     // null: the newest page
let olderBefore = null;    // the API's next_before for this page
const rows = new Map();    // capture id → its row

function progressText(c) {
  const p = c.progress || {};
  const frame = p.of ? 'frame ' + p.frame + ' of ' + p.of : '';
  return [frame, p.stage].filter(Boolean).join(' · ');
}

function stateCell(state) {
  return el('span', { class: 'pill ' + state, 'data-state': state }, state);
}

async function captureAction(id, final) {
  const resp = await api('/v1/captures/' + id, { method: 'DELETE' });
  if (!resp.ok && resp.status !== 204) {
    alert((await errorOf(resp)).message);
  }
  if (final && currentView === 'capture') location.hash = '#/';
  await refreshList();
}

function captureRow(c) {
  const final = FINAL.has(c.state);
  return el('tr', { 'data-id': c.id },
    el('td', {}, el('a', { href: '#/captures/' + c.id }, c.id.slice(0, 8))),
    el('td', {}, new Date(c.created_unix_ms).toLocaleString()),
    el('td', { class: 'state' }, stateCell(c.state)),
    el('td', { class: 'progress num' }, progressText(c) + (c.error ? ' — ' + c.error : '')),
    el('td', {}, el('button', {
      type: 'button',
      onclick: () => captureAction(c.id, final),
    }, final ? 'delete' : 'cancel')));
}

let listGeneration = 0;

async function refreshList() {
  const mine = ++listGeneration;
  const q = '/v1/captures?limit=' + PAGE + (pageBefore ? '&before=' + pageBefore : '');
  try {
    const page = await getJson(q);
    if (mine !== listGeneration) return; // a newer read is on its way
    const body = $('captures').querySelector('tbody');
    body.replaceChildren();
    rows.clear();
    for (const c of page.captures) {
      const row = captureRow(c);
      rows.set(c.id, row);
      body.append(row);
    }
    if (!page.captures.length) body.append(el('tr', {}, el('td', { colspan: 5 }, 'no captures yet')));
    olderBefore = page.next_before;
    $('page-older').disabled = !olderBefore;
    $('page-newest').disabled = !pageBefore;
    acquiring.clear();
    for (const c of page.captures) if (c.state === 'acquiring') acquiring.add(c.id);
    capturing = acquiring.size > 0;
  } catch (e) {
    console.warn('captures:', e.message);
  }
}

/** An event's progress in words: frame k of N · stage · step d/t. */
function progressWords(e) {
  const step = e.step ? ' · ' + e.step.name + ' ' + e.step.done + '/' + e.step.total : '';
  return (e.frames_total ? 'frame ' + e.frames_done + ' of ' + e.frames_total : '') +
    (e.stage ? ' · ' + e.stage : '') + step;
}

function onProgress(event, e) {
  if (event === 'lagged') { resync(); return; }
  if (event !== 'progress') return;
  // Which captures hold the camera now (one at a time, but events of others interleave).
  if (e.state === 'acquiring') acquiring.add(e.capture);
  else acquiring.delete(e.capture);
  capturing = acquiring.size > 0;
  const row = rows.get(e.capture);
  if (!row) {
    if (!pageBefore) refreshList();
  } else {
    row.querySelector('td.state').replaceChildren(stateCell(e.state));
    row.querySelector('td.progress').textContent =
      progressWords(e) + (e.error ? ' — ' + e.error : '');
    if (FINAL.has(e.state)) refreshList();
  }
  if (currentView === 'capture' && shownCapture === e.capture) {
    showCaptureState(e);
    if (FINAL.has(e.state)) openCapture(e.capture);
  }
}

// ---------------------------------------------------------------- capture page

let currentView = 'home';
let shownCapture = null;
let shownFinal = false;

const TIMING_PARTS = [
  ['queued_s', 'queued', '#6e7681'],
  ['move_s', 'move', '#58a6ff'],
  ['exposure_s', 'exposure', '#d29922'],
  ['transfer_s', 'transfer', '#a371f7'],
  ['store_s', 'store', '#8b949e'],
  ['detect_s', 'detection', '#f778ba'],
  ['reconstruct_s', 'reconstruction', '#3fb950'],
];

function showTimings(t) {
  const bar = $('timings');
  const legend = $('timings-legend');
  bar.replaceChildren();
  legend.replaceChildren();
  if (!t) { legend.textContent = 'not yet'; return; }
  const total = TIMING_PARTS.reduce((s, [k]) => s + (t[k] || 0), 0) || 1;
  for (const [k, name, colour] of TIMING_PARTS) {
    const v = t[k] || 0;
    bar.append(el('div', { title: name + ' ' + fmt(v) + ' s', style: 'width:' + (100 * v / total) + '%;background:' + colour }));
    legend.append(el('span', {}, el('i', { style: 'background:' + colour }), name + ' ' + fmt(v, 2) + ' s'));
  }
  if (typeof t.total_s === 'number') legend.append(el('span', {}, 'total ' + fmt(t.total_s, 2) + ' s'));
}

function showCaptureState(e) {
  const st = $('cap-state');
  st.textContent = e.state;
  st.className = 'pill ' + e.state;
  st.dataset.state = e.state;
  $('cap-progress').textContent = progressWords(e);
  $('cap-error').textContent = e.error || '';
}

const RESULT_NAMES = ['allfocus.png', 'depth_m.pfm', 'depth_mm.png', 'depth_preview.png',
  'confidence.png', 'cloud.ply', 'targets.json', 'report.json', 'stack.toml', 'job.json'];

/** A download link that fetches with the token and saves the file. */
function downloadLink(path, name, label = name) {
  return el('a', {
    href: path,
    onclick: async (ev) => {
      ev.preventDefault();
      try {
        const url = await blobUrl(path);
        const a = el('a', { href: url, download: name });
        document.body.append(a);
        a.click();
        a.remove();
        setTimeout(() => URL.revokeObjectURL(url), 10000);
      } catch (e) {
        alert(name + ': ' + e.message);
      }
    },
  }, label);
}

/** Empty the capture page's pictures, readout and cloud (another capture is coming). */
function clearCapturePage() {
  for (const id of ['allfocus', 'depth', 'confidence']) {
    const c = $(id);
    c.width = 1;
    c.height = 1;
  }
  $('depth-bar').getContext('2d').clearRect(0, 0, $('depth-bar').width, $('depth-bar').height);
  depthMap = null;
  $('depth-readout').textContent = '';
  $('targets-note').textContent = '';
  $('frames').replaceChildren();
  $('downloads').replaceChildren();
  $('cloud-select').replaceChildren();
  $('cloud-note').textContent = '';
  viewer.count = 0;
  drawCloud();
  for (const u of thumbnailUrls.splice(0)) URL.revokeObjectURL(u);
}

async function openCapture(id) {
  const mine = ++openGeneration;
  if (drawnCapture !== id) {
    clearCapturePage();
    drawnCapture = id;
  }
  shownCapture = id;
  let c;
  try {
    c = await getJson('/v1/captures/' + id);
  } catch (e) {
    if (mine !== openGeneration) return;
    $('cap-id').textContent = id;
    $('cap-error').textContent = e.message;
    return;
  }
  if (mine !== openGeneration) return;
  $('cap-id').textContent = c.id;
  const p = c.progress || {};
  showCaptureState({ state: c.state, frames_done: p.frame, frames_total: p.of, stage: p.stage, error: c.error });
  const final = FINAL.has(c.state);
  $('cap-cancel').hidden = final;
  $('cap-delete').hidden = !final;
  showTimings(c.timings && Object.keys(c.timings).length ? c.timings : null);
  if (final && shownFinal === id) return; // its results are drawn already
  shownFinal = final ? id : null;
  clearCapturePage();
  const base = '/v1/captures/' + id;
  const dl = $('downloads');
  showFrames(base, mine);
  if (c.state !== 'done') {
    dl.textContent = {
      failed: 'no results: the capture failed',
      cancelled: 'no results: the capture was cancelled',
    }[c.state] || 'results come when it is done';
    return;
  }
  for (const name of RESULT_NAMES) dl.append(downloadLink(base + '/' + name, name));
  const targets = await getJson(base + '/targets.json').catch(() => null);
  if (mine !== openGeneration) return;
  for (const t of (targets && targets.targets) || []) {
    if (t.cloud && typeof t.n === 'number') {
      dl.append(downloadLink(base + '/targets/' + t.n + '/cloud.ply', 'target ' + t.n + ' cloud.ply'));
    }
  }
  await Promise.all([
    showAllFocus(base, targets, mine),
    showDepth(base, mine),
    showPicture('confidence', base + '/confidence.png', mine),
    setupClouds(base, targets, mine),
  ]);
}

let openGeneration = 0;
/** The capture whose page is drawn (null: none). */
let drawnCapture = null;
/** The frame strip's object URLs, released when the page is drawn again. */
const thumbnailUrls = [];

async function showFrames(base, mine) {
  const strip = $('frames');
  let list;
  try {
    list = await getJson(base + '/frames');
  } catch (e) {
    if (mine === openGeneration) strip.textContent = e.message;
    return;
  }
  if (mine !== openGeneration) return;
  strip.replaceChildren();
  const imgs = [];
  for (const f of list.frames) {
    const img = el('img', { alt: 'frame ' + f.index });
    const where = [
      typeof f.lens_position_steps === 'number' ? 'lens ' + f.lens_position_steps : null,
      typeof f.focus_distance_m === 'number' ? fmt(f.focus_distance_m) + ' m' : null,
    ].filter(Boolean).join(' · ');
    strip.append(el('figure', {}, img, el('figcaption', {}, '#' + f.index + ' ' + where + ' ',
      downloadLink(f.url, 'frame_' + String(f.index).padStart(2, '0') + '.png', 'png'))));
    imgs.push([img, f]);
  }
  // One thumbnail at a time: each is a full frame decoded by the daemon.
  for (const [img, f] of imgs) {
    try {
      const u = await blobUrl(f.url + '?max_width=160');
      if (mine !== openGeneration) { URL.revokeObjectURL(u); return; }
      thumbnailUrls.push(u);
      img.src = u;
    } catch (_) {
      img.alt = 'frame ' + f.index + ' unavailable';
    }
  }
}

async function showPicture(canvasId, path, mine) {
  const canvas = $(canvasId);
  try {
    const url = await blobUrl(path);
    const img = await loadImage(url).finally(() => URL.revokeObjectURL(url));
    if (mine !== openGeneration) return null;
    canvas.width = img.naturalWidth;
    canvas.height = img.naturalHeight;
    canvas.getContext('2d').drawImage(img, 0, 0);
    return canvas;
  } catch (e) {
    if (mine === openGeneration) {
      canvas.width = 1;
      canvas.height = 1;
    }
    return null;
  }
}

async function showAllFocus(base, targets, mine) {
  const canvas = await showPicture('allfocus', base + '/allfocus.png', mine);
  const note = $('targets-note');
  if (!canvas) { note.textContent = 'no all-in-focus image'; return; }
  const list = (targets && targets.targets) || [];
  note.textContent = list.length ? list.length + ' target' + (list.length > 1 ? 's' : '') : 'no targets';
  const g = canvas.getContext('2d');
  const lw = Math.max(2, canvas.width / 400);
  g.lineWidth = lw;
  g.font = Math.max(8, Math.round(canvas.width / 40)) + 'px sans-serif';
  list.forEach((t, i) => {
    const [x0, y0, x1, y1] = t.box || [0, 0, 0, 0];
    const hue = (i * 67) % 360;
    g.strokeStyle = 'hsl(' + hue + ',90%,55%)';
    g.strokeRect(x0, y0, x1 - x0, y1 - y0);
    const d = t.depth_m && typeof t.depth_m.median === 'number' ? ' ' + fmt(t.depth_m.median, 2) + ' m' : '';
    const label = (t.class || 'target') + d;
    const w = g.measureText(label).width + 8;
    const h = parseInt(g.font, 10) + 6;
    g.fillStyle = 'hsl(' + hue + ',90%,30%)';
    g.fillRect(x0, Math.max(0, y0 - h), w, h);
    g.fillStyle = '#fff';
    g.fillText(label, x0 + 4, Math.max(h - 5, y0 - 5));
  });
}

// ---------------------------------------------------------------- depth map

/** A PFM (Pf grey or PF colour; negative scale: little-endian) as {width, height, data}, top row first. */
function parsePfm(buf) {
  const bytes = new Uint8Array(buf);
  let pos = 0;
  const token = () => {
    while (pos < bytes.length && /\s/.test(String.fromCharCode(bytes[pos]))) pos++;
    let s = '';
    while (pos < bytes.length && !/\s/.test(String.fromCharCode(bytes[pos]))) s += String.fromCharCode(bytes[pos++]);
    return s;
  };
  const magic = token();
  const width = parseInt(token(), 10);
  const height = parseInt(token(), 10);
  const scale = parseFloat(token());
  pos++; // the one whitespace byte after the scale
  const channels = magic === 'PF' ? 3 : 1;
  if ((magic !== 'Pf' && magic !== 'PF') || !(width > 0) || !(height > 0)) throw new Error('not a PFM');
  const view = new DataView(buf, pos);
  const little = scale < 0;
  const data = new Float32Array(width * height);
  for (let y = 0; y < height; y++) {
    const src = (height - 1 - y) * width; // PFM rows run bottom to top
    for (let x = 0; x < width; x++) {
      data[y * width + x] = view.getFloat32(((src + x) * channels) * 4, little);
    }
  }
  return { width, height, data };
}

/** Turbo-like colour map (Mikhailov 2019, polynomial fit), t in [0, 1] → [r, g, b] 0–255. */
function turbo(t) {
  t = Math.min(1, Math.max(0, t));
  const r = 0.13572138 + t * (4.61539260 + t * (-42.66032258 + t * (132.13108234 + t * (-152.94239396 + t * 59.28637943))));
  const g = 0.09140261 + t * (2.19418839 + t * (4.84296658 + t * (-14.18503333 + t * (4.27729857 + t * 2.82956604))));
  const b = 0.10667330 + t * (12.64194608 + t * (-60.58204836 + t * (110.36276771 + t * (-89.90310912 + t * 27.34824973))));
  return [r, g, b].map((v) => Math.round(255 * Math.min(1, Math.max(0, v))));
}

/** The 2nd and 98th percentiles of the finite, positive depths (one outlier cannot wash it out). */
function depthRange(data) {
  const v = Array.from(data).filter((d) => Number.isFinite(d) && d > 0).sort((a, b) => a - b);
  if (!v.length) return [0, 1];
  const lo = v[Math.floor(0.02 * (v.length - 1))];
  const hi = v[Math.floor(0.98 * (v.length - 1))];
  return hi > lo ? [lo, hi] : [lo, lo + 1e-3];
}

let depthMap = null;

async function showDepth(base, mine) {
  const canvas = $('depth');
  const readout = $('depth-readout');
  try {
    const resp = await api(base + '/depth_m.pfm');
    if (!resp.ok) throw new Error((await errorOf(resp)).message);
    const map = parsePfm(await resp.arrayBuffer());
    if (mine !== openGeneration) return;
    const [lo, hi] = depthRange(map.data);
    canvas.width = map.width;
    canvas.height = map.height;
    const g = canvas.getContext('2d');
    const img = g.createImageData(map.width, map.height);
    for (let i = 0; i < map.data.length; i++) {
      const d = map.data[i];
      const [r, gg, b] = Number.isFinite(d) && d > 0 ? turbo((d - lo) / (hi - lo)) : [0, 0, 0];
      img.data.set([r, gg, b, 255], 4 * i);
    }
    g.putImageData(img, 0, 0);
    depthMap = Object.assign(map, { lo, hi });
    drawColourBar(lo, hi);
    readout.textContent = 'point at the depth map (' + fmt(lo, 2) + ' – ' + fmt(hi, 2) + ' m)';
  } catch (e) {
    if (mine !== openGeneration) return;
    depthMap = null;
    canvas.width = 1;
    canvas.height = 1;
    readout.textContent = 'no depth map: ' + e.message;
  }
}

function drawColourBar(lo, hi) {
  const c = $('depth-bar');
  const g = c.getContext('2d');
  g.clearRect(0, 0, c.width, c.height);
  for (let x = 0; x < c.width; x++) {
    const [r, gg, b] = turbo(x / (c.width - 1));
    g.fillStyle = 'rgb(' + r + ',' + gg + ',' + b + ')';
    g.fillRect(x, 0, 1, 20);
  }
  g.fillStyle = '#e3e6ea';
  g.font = '12px sans-serif';
  const ticks = 5;
  for (let i = 0; i < ticks; i++) {
    const f = i / (ticks - 1);
    const x = f * (c.width - 1);
    g.fillRect(x, 20, 1, 5);
    const label = fmt(lo + f * (hi - lo), 2) + (i === ticks - 1 ? ' m' : '');
    const w = g.measureText(label).width;
    g.fillText(label, Math.min(Math.max(0, x - w / 2), c.width - w), 38);
  }
}

function depthUnderPointer(ev) {
  if (!depthMap) return;
  const c = $('depth');
  const r = c.getBoundingClientRect();
  const x = Math.floor((ev.clientX - r.left) / r.width * depthMap.width);
  const y = Math.floor((ev.clientY - r.top) / r.height * depthMap.height);
  if (x < 0 || y < 0 || x >= depthMap.width || y >= depthMap.height) return;
  const d = depthMap.data[y * depthMap.width + x];
  $('depth-readout').textContent = 'x ' + x + ', y ' + y + ': ' +
    (Number.isFinite(d) && d > 0 ? d.toFixed(3) + ' m' : 'no depth');
}

// ---------------------------------------------------------------- point cloud (WebGL)

/** focusd's binary PLY (float x y z, uchar r g b) → {positions, colours, count}. */
function parsePly(buf) {
  const bytes = new Uint8Array(buf);
  // The header's end, found in the bytes (a comment need not be ASCII).
  const marker = new TextEncoder().encode('end_header\n');
  let endByte = -1;
  for (let i = 0; i + marker.length <= Math.min(bytes.length, 1 << 16); i++) {
    let k = 0;
    while (k < marker.length && bytes[i + k] === marker[k]) k++;
    if (k === marker.length) { endByte = i; break; }
  }
  if (endByte < 0) throw new Error('not a PLY file (no end_header)');
  const head = new TextDecoder().decode(bytes.subarray(0, endByte));
  if (!head.startsWith('ply\n')) throw new Error('not a PLY file');
  if (!head.includes('format binary_little_endian 1.0')) throw new Error('only binary little-endian PLY');
  const m = head.match(/element vertex (\d+)/);
  const count = m ? parseInt(m[1], 10) : 0;
  const props = head.split('\n').filter((l) => l.startsWith('property'));
  const stride = props.reduce((s, p) => s + (p.includes('float') ? 4 : 1), 0);
  if (stride !== 15) throw new Error('unexpected PLY layout');
  const view = new DataView(buf, endByte + marker.length);
  const n = Math.min(count, Math.floor(view.byteLength / stride));
  const positions = new Float32Array(3 * n);
  const colours = new Uint8Array(3 * n);
  for (let i = 0; i < n; i++) {
    const o = i * stride;
    positions[3 * i] = view.getFloat32(o, true);
    positions[3 * i + 1] = view.getFloat32(o + 4, true);
    positions[3 * i + 2] = view.getFloat32(o + 8, true);
    colours[3 * i] = view.getUint8(o + 12);
    colours[3 * i + 1] = view.getUint8(o + 13);
    colours[3 * i + 2] = view.getUint8(o + 14);
  }
  return { positions, colours, count: n };
}

const VERTEX = `
attribute vec3 position;
attribute vec3 colour;
uniform mat4 view_from_camera;
uniform float point_size;
uniform int by_depth;
uniform vec2 z_range;
varying vec3 v_colour;
vec3 turbo(float t) {
  t = clamp(t, 0.0, 1.0);
  vec3 c0 = vec3(0.13572138, 0.09140261, 0.10667330);
  vec3 c1 = vec3(4.61539260, 2.19418839, 12.64194608);
  vec3 c2 = vec3(-42.66032258, 4.84296658, -60.58204836);
  vec3 c3 = vec3(132.13108234, -14.18503333, 110.36276771);
  vec3 c4 = vec3(-152.94239396, 4.27729857, -89.90310912);
  vec3 c5 = vec3(59.28637943, 2.82956604, 27.34824973);
  return clamp(c0 + t * (c1 + t * (c2 + t * (c3 + t * (c4 + t * c5)))), 0.0, 1.0);
}
void main() {
  gl_Position = view_from_camera * vec4(position, 1.0);
  gl_PointSize = point_size;
  v_colour = by_depth == 1 ? turbo((position.z - z_range.x) / (z_range.y - z_range.x)) : colour;
}`;

const FRAGMENT = `
precision mediump float;
varying vec3 v_colour;
void main() { gl_FragColor = vec4(v_colour, 1.0); }`;

const viewer = {
  gl: null, program: null, buffers: null, count: 0,
  centre: [0, 0, 1], radius: 1, zRange: [0, 1],
  yaw: 0, pitch: 0, distance: 3, pan: [0, 0],
};

function initGl() {
  const canvas = $('cloud');
  // preserveDrawingBuffer: the picture can be read back (screenshots, tests).
  const gl = canvas.getContext('webgl', { preserveDrawingBuffer: true, antialias: false });
  if (!gl) { $('cloud-note').textContent = 'this browser has no WebGL'; return; }
  const compile = (type, src) => {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  };
  const p = gl.createProgram();
  gl.attachShader(p, compile(gl.VERTEX_SHADER, VERTEX));
  gl.attachShader(p, compile(gl.FRAGMENT_SHADER, FRAGMENT));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
  viewer.gl = gl;
  viewer.program = p;
  viewer.buffers = { position: gl.createBuffer(), colour: gl.createBuffer() };
  let drag = null;
  canvas.addEventListener('contextmenu', (e) => e.preventDefault());
  canvas.addEventListener('pointerdown', (e) => {
    drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 };
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener('pointerup', () => { drag = null; });
  canvas.addEventListener('pointermove', (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x;
    const dy = e.clientY - drag.y;
    drag.x = e.clientX;
    drag.y = e.clientY;
    if (drag.pan) {
      const k = viewer.distance / canvas.clientHeight;
      viewer.pan[0] += dx * k;
      viewer.pan[1] += dy * k;
    } else {
      viewer.yaw += dx * 0.01;
      viewer.pitch = Math.max(-1.5, Math.min(1.5, viewer.pitch + dy * 0.01));
    }
    drawCloud();
  });
  canvas.addEventListener('wheel', (e) => {
    e.preventDefault();
    viewer.distance = Math.max(0.01, viewer.distance * Math.exp(e.deltaY * 0.001));
    drawCloud();
  }, { passive: false });
}

/** The column-major 4×4 product a·b. */
function mul(a, b) {
  const o = new Float32Array(16);
  for (let c = 0; c < 4; c++) {
    for (let r = 0; r < 4; r++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      o[c * 4 + r] = s;
    }
  }
  return o;
}

/**
 * Clip coordinates from focusd's camera frame (x right, y down, z forward, metres): orbit
 * about the cloud's centre, then a perspective with y up on screen.
 */
function viewMatrix(aspect) {
  const [cx, cy, cz] = viewer.centre;
  const cyw = Math.cos(viewer.yaw), syw = Math.sin(viewer.yaw);
  const cp = Math.cos(viewer.pitch), sp = Math.sin(viewer.pitch);
  // Move the centre to the origin, flip y and z (camera frame → y up, looking down −z),
  // rotate (yaw about y, pitch about x), step back by the distance, pan.
  const toCentre = new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, -cx, -cy, -cz, 1]);
  const flip = new Float32Array([1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]);
  const yaw = new Float32Array([cyw, 0, -syw, 0, 0, 1, 0, 0, syw, 0, cyw, 0, 0, 0, 0, 1]);
  const pitch = new Float32Array([1, 0, 0, 0, 0, cp, sp, 0, 0, -sp, cp, 0, 0, 0, 0, 1]);
  const back = new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, viewer.pan[0], -viewer.pan[1], -viewer.distance, 1]);
  const near = Math.max(1e-3, viewer.distance - 4 * viewer.radius);
  const far = viewer.distance + 4 * viewer.radius;
  const f = 1 / Math.tan(0.5 * 0.8);
  const proj = new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1, 0, 0, 2 * far * near / (near - far), 0]);
  return mul(proj, mul(back, mul(pitch, mul(yaw, mul(flip, toCentre)))));
}

function drawCloud() {
  const gl = viewer.gl;
  if (!gl) return;
  const canvas = gl.canvas;
  gl.viewport(0, 0, canvas.width, canvas.height);
  gl.clearColor(0.043, 0.051, 0.063, 1);
  gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  if (!viewer.count) return;
  gl.enable(gl.DEPTH_TEST);
  gl.useProgram(viewer.program);
  const loc = (n) => gl.getAttribLocation(viewer.program, n);
  gl.bindBuffer(gl.ARRAY_BUFFER, viewer.buffers.position);
  gl.enableVertexAttribArray(loc('position'));
  gl.vertexAttribPointer(loc('position'), 3, gl.FLOAT, false, 0, 0);
  gl.bindBuffer(gl.ARRAY_BUFFER, viewer.buffers.colour);
  gl.enableVertexAttribArray(loc('colour'));
  gl.vertexAttribPointer(loc('colour'), 3, gl.UNSIGNED_BYTE, true, 0, 0);
  const u = (n) => gl.getUniformLocation(viewer.program, n);
  gl.uniformMatrix4fv(u('view_from_camera'), false, viewMatrix(canvas.width / canvas.height));
  // In canvas pixels, shown at the canvas's CSS size: the slider's sizes are screen pixels
  // at that scale.
  const cssScale = canvas.width / Math.max(1, canvas.clientWidth || canvas.width);
  gl.uniform1f(u('point_size'), parseFloat($('cloud-size').value) * cssScale);
  gl.uniform1i(u('by_depth'), $('cloud-colour').value === 'depth' ? 1 : 0);
  gl.uniform2f(u('z_range'), viewer.zRange[0], viewer.zRange[1]);
  gl.drawArrays(gl.POINTS, 0, viewer.count);
}

function resetView() {
  viewer.yaw = 0;
  viewer.pitch = 0;
  viewer.pan = [0, 0];
  // From the camera's own place: the cloud first looks like the image it came from.
  viewer.distance = Math.max(viewer.centre[2], viewer.radius);
  drawCloud();
}

function showCloud(cloud) {
  const gl = viewer.gl;
  if (!gl) return;
  const { positions, colours, count } = cloud;
  gl.bindBuffer(gl.ARRAY_BUFFER, viewer.buffers.position);
  gl.bufferData(gl.ARRAY_BUFFER, positions, gl.STATIC_DRAW);
  gl.bindBuffer(gl.ARRAY_BUFFER, viewer.buffers.colour);
  gl.bufferData(gl.ARRAY_BUFFER, colours, gl.STATIC_DRAW);
  viewer.count = count;
  // Centre and size from the median and the spread, robust to a few far points.
  const axis = (k) => {
    const v = [];
    const step = Math.max(1, Math.floor(count / 20000));
    for (let i = 0; i < count; i += step) v.push(positions[3 * i + k]);
    v.sort((a, b) => a - b);
    return [v[Math.floor(0.02 * (v.length - 1))], v[Math.floor(0.5 * (v.length - 1))], v[Math.floor(0.98 * (v.length - 1))]];
  };
  if (count) {
    const [x, y, z] = [axis(0), axis(1), axis(2)];
    viewer.centre = [x[1], y[1], z[1]];
    viewer.radius = Math.max(1e-3, 0.5 * Math.hypot(x[2] - x[0], y[2] - y[0], z[2] - z[0]));
    viewer.zRange = z[2] > z[0] ? [z[0], z[2]] : [z[0], z[0] + 1e-3];
  }
  $('cloud-note').textContent = count.toLocaleString() + ' points';
  resetView();
}

let cloudBase = null;

let cloudGeneration = 0;

async function loadCloud(path, mine) {
  const pick = ++cloudGeneration;
  const current = () => mine === openGeneration && pick === cloudGeneration;
  $('cloud-note').textContent = 'loading…';
  try {
    const resp = await api(path);
    if (!resp.ok) throw new Error((await errorOf(resp)).message);
    const cloud = parsePly(await resp.arrayBuffer());
    if (!current()) return;
    showCloud(cloud);
  } catch (e) {
    if (!current()) return;
    viewer.count = 0;
    drawCloud();
    $('cloud-note').textContent = 'no cloud: ' + e.message;
  }
}

async function setupClouds(base, targets, mine) {
  const select = $('cloud-select');
  select.replaceChildren(el('option', { value: base + '/cloud.ply' }, 'scene'));
  for (const t of (targets && targets.targets) || []) {
    if (t.cloud && typeof t.n === 'number') {
      select.append(el('option', { value: base + '/targets/' + t.n + '/cloud.ply' },
        'target ' + t.n + ' (' + (t.class || 'target') + ', ' + (t.points || 0) + ' points)'));
    }
  }
  cloudBase = base;
  await loadCloud(select.value, mine);
}

// ---------------------------------------------------------------- views

function route() {
  const m = location.hash.match(/^#\/captures\/([0-9a-f-]{36})$/);
  currentView = m ? 'capture' : 'home';
  $('home-view').hidden = !!m;
  $('capture-view').hidden = !m;
  if (m) {
    shownFinal = false;
    openCapture(m[1]);
  } else {
    shownCapture = null;
    refreshList();
  }
}

function start() {
  $('token-button').addEventListener('click', () => askToken(''));
  $('trigger-form').addEventListener('submit', submitTrigger);
  $('preview-once').addEventListener('click', takePreview);
  $('page-older').addEventListener('click', () => { if (olderBefore) { pageBefore = olderBefore; refreshList(); } });
  $('page-newest').addEventListener('click', () => { pageBefore = null; refreshList(); });
  $('cap-cancel').addEventListener('click', () => shownCapture && captureAction(shownCapture, false));
  $('cap-delete').addEventListener('click', () => {
    if (shownCapture && confirm('Delete this capture and its files?')) captureAction(shownCapture, true);
  });
  $('depth').addEventListener('pointermove', depthUnderPointer);
  $('cloud-colour').addEventListener('change', drawCloud);
  $('cloud-size').addEventListener('input', drawCloud);
  $('cloud-reset').addEventListener('click', resetView);
  $('cloud-select').addEventListener('change', () => loadCloud($('cloud-select').value, openGeneration));
  try { initGl(); } catch (e) { $('cloud-note').textContent = 'WebGL: ' + e.message; }
  listeners.push(onProgress);
  window.addEventListener('hashchange', route);
  refreshDevice();
  setInterval(refreshDevice, 2000);
  livePreviewLoop();
  followEvents();
  route();
}

document.addEventListener('DOMContentLoaded', start);
