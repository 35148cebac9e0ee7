// The staff dashboard: wires the map view, robot panels, editor, history, 3D view and login together.
import { api, ApiError } from './api.js';
import { MapDraft } from './editor.js';
import { gridPoints, pantryApproach, wrapAngle } from './geometry.js';
import { MapView } from './mapview.js';
import { describeDevice, describeState, formatPlusMinus, errorBound, LEVEL_COLOURS } from './words.js';

const $ = (sel, root = document) => root.querySelector(sel);
const DEG = 180 / Math.PI;

const state = {
  role: 'none', // none | viewer | editor | admin
  user: null,
  map: null, // the active map from the server (with .version)
  draft: null, // MapDraft while editing
  editing: false,
  tool: 'select',
  selected: null, // {kind: 'table'|'tag', id}
  problems: [],
  robots: new Map(), // id -> {id, name, pose, receivedAt, card, diag, devices}
  ws: null,
  wsBackoff: 500,
  pickPoseFor: null,
  historySelected: null,
};

const canEdit = () => state.role === 'editor' || state.role === 'admin';

// ---------------------------------------------------------------------------------------------
// Messages: every failure says what happened and what to do.
// `topic` names what an error is about ('form', 'network'), so that the next success of that kind
// can take it down again (clearBanner): errors used to stay up after the problem was fixed.
function showBanner(kind, title, text = '', problems = [], topic = '') {
  const b = $('#banner');
  b.dataset.kind = kind;
  b.dataset.topic = topic;
  $('#banner-title').textContent = title;
  $('#banner-text').textContent = text;
  const ul = $('#banner-problems');
  ul.replaceChildren(...problems.map((p) => { const li = document.createElement('li'); li.textContent = problemText(p); return li; }));
  b.hidden = false;
  // Good news and hints go away by themselves; errors stay until read and closed.
  clearTimeout(showBanner.timer);
  if (kind === 'ok' || kind === 'info') showBanner.timer = setTimeout(() => { b.hidden = true; }, kind === 'ok' ? 4000 : 9000);
}

function clearBanner(topic) {
  const b = $('#banner');
  if (!b.hidden && b.dataset.kind === 'error' && b.dataset.topic === topic) b.hidden = true;
}

// A form's own error: the banner says what is wrong and the offending input is marked.
function formError(form, fieldName, title, text) {
  const input = fieldName && form?.elements[fieldName];
  if (input) { input.setAttribute('aria-invalid', 'true'); input.focus(); }
  showBanner('error', title, text, [], 'form');
  return false;
}
function clearFormErrors(form) {
  for (const i of form?.elements || []) i.removeAttribute?.('aria-invalid');
}

function showError(err, what) {
  if (err instanceof ApiError) {
    showBanner('error', `${what}: ${err.message}`, err.advice, err.problems, err.status === 0 ? 'network' : '');
  } else {
    showBanner('error', `${what}: ${err?.message || err}`, 'Reload the page; if it persists tell the manager.');
  }
}

function problemText(p) {
  const where = p.table != null ? `Table ${p.table}: ` : p.tag != null ? `Tag ${p.tag}: ` : '';
  return `${where}${p.message || p.kind || JSON.stringify(p)}`;
}

$('#banner-close').addEventListener('click', () => { $('#banner').hidden = true; });

// ---------------------------------------------------------------------------------------------
// Tabs
function selectTab(name) {
  document.body.dataset.tab = name;
  for (const b of document.querySelectorAll('.tabs [role=tab]')) b.setAttribute('aria-selected', String(b.dataset.tab === name));
  for (const p of document.querySelectorAll('.tab-page')) p.hidden = p.dataset.page !== name;
  if (name === 'viz') loadViz();
  if (name === 'history') loadHistory();
  if (name === 'map') mapView.fit();
}
for (const b of document.querySelectorAll('.tabs [role=tab]')) b.addEventListener('click', () => selectTab(b.dataset.tab));

// ---------------------------------------------------------------------------------------------
// Login
async function refreshMe() {
  try {
    const { data } = await api.get('/api/auth/session');
    state.user = data?.user?.name || null;
    state.role = data?.user?.role || 'none';
  } catch (e) {
    state.user = null;
    state.role = 'none';
  }
  document.body.dataset.role = state.role;
  $('#who').textContent = state.user ? `${state.user} (${state.role})` : 'Not logged in';
  $('#login-button').hidden = !!state.user;
  $('#logout-button').hidden = !state.user;
  if (!canEdit() && state.editing) {
    // A viewer (or nobody) cannot save the draft, but it is kept in the page, not thrown away (the
    // session-ended message promises so): an editor's login brings it back.
    const kept = hasUnsavedDraft() ? state.draft : null;
    stopEditing(true);
    state.keptDraft = kept;
  } else if (canEdit() && state.keptDraft && !state.editing && state.map) {
    const kept = state.keptDraft;
    state.keptDraft = null;
    startEditing(kept);
    if (String(kept.version) !== String(state.map.version)) $('#rebase').hidden = false;
  }
  renderRobotCards();
}

// The session ended under an open draft (logged out in another tab, expired): say so and offer
// the login, keeping the draft, which a login as an editor lets one save. refreshMe would stop
// the editing and throw the draft away.
// Bumped at each login: a 401 answering a request sent before the latest login is about the old
// session, not this one, and must not log the page out again.
state.sessionEpoch = 0;

function sessionEnded(sentInEpoch = state.sessionEpoch) {
  if (sentInEpoch !== state.sessionEpoch) return;
  state.user = null;
  $('#who').textContent = 'Not logged in (your session ended)';
  $('#login-button').hidden = false;
  $('#logout-button').hidden = true;
  showBanner('error', 'Not saved: you are no longer logged in.',
    'Your changes are kept in this page. Log in again (top right), then save.');
  $('#login-error').textContent = '';
  if (!$('#login-dialog').open) $('#login-dialog').showModal();
}

$('#login-button').addEventListener('click', () => { $('#login-error').textContent = ''; $('#login-dialog').showModal(); });
$('#login-form').addEventListener('submit', async (e) => {
  const submitter = e.submitter?.value;
  if (submitter === 'cancel') return;
  e.preventDefault();
  const f = new FormData(e.target);
  try {
    await api.post('/api/auth/login', { name: String(f.get('name')).trim(), token: String(f.get('token')).trim() });
    state.sessionEpoch += 1;
    $('#login-dialog').close();
    e.target.reset();
    await refreshMe();
    if (state.keptDraft) {
      showBanner('error', `Logged in as ${state.user}, who cannot save map changes.`,
        'Your unsaved map changes are kept in this page (not shown while you look). To save them, log out and log in with an editor account.');
    } else {
      showBanner('ok', `Logged in as ${state.user}.`, canEdit() ? (state.editing && state.draft?.dirty ? 'Your changes are still here; you can save them now.' : 'You can edit the map.')
        : 'You can look at everything; editing needs an editor account.');
    }
    if (!state.map) await loadMap();
  } catch (err) {
    // A 429 from the service already says how long to wait ("wait 4 s"): the generic "wait a
    // minute" after it contradicted it.
    $('#login-error').textContent = err.status === 401 || err.status === 403
      ? 'That name and token do not match. Check the token you were given (it is case-sensitive).'
      : err.status === 429 && /\bwait\b/i.test(err.message) ? `${err.message}.`
      : `${err.message}. ${err.advice || ''}`;
  }
});
// An old answer does not stay under what the person types next.
$('#login-form').addEventListener('input', () => { $('#login-error').textContent = ''; });
$('#logout-button').addEventListener('click', async () => {
  if (state.editing && state.draft?.dirty && !confirm('Log out and lose your unsaved map changes?')) return;
  if (state.editing) stopEditing(true);   // confirmed: thrown away (a draft kept over a viewer's login stays)
  try { await api.post('/api/auth/logout', {}); } catch (e) { /* already logged out */ }
  await refreshMe();
});

// ---------------------------------------------------------------------------------------------
// The map
const svg = $('#map');
const mapView = new MapView(svg, {
  onItemDown: (item, world) => {
    if (!state.editing) return false;
    if (state.tool !== 'select') return false;
    if (item.kind === 'table' || item.kind === 'tag' || item.kind === 'turn') {
      const sel = item.kind === 'turn' ? { kind: 'table', id: item.id } : item;
      const other = state.selected?.kind !== sel.kind || state.selected?.id !== sel.id;
      if (other && !applyPendingEdits()) return false;   // stays on the item with the bad value
      state.draft.checkpoint(item.kind === 'turn' ? `turn table ${item.id}` : `move ${item.kind} ${item.id}`);
      if (other) { state.selected = sel; renderDraft(); }
      // Drag keeps the grab offset so the table does not jump under the finger.
      const obj = item.kind === 'tag' ? state.draft.tag(item.id) : state.draft.table(item.id);
      state.dragOffset = obj ? [obj.x - world[0], obj.y - world[1]] : [0, 0];
      return true;
    }
    return false;
  },
  onItemDrag: (item, world) => {
    const [dx, dy] = state.dragOffset || [0, 0];
    if (item.kind === 'table') state.draft.moveTable(item.id, world[0] + dx, world[1] + dy);
    else if (item.kind === 'tag') state.draft.moveTag(item.id, world[0] + dx, world[1] + dy);
    else if (item.kind === 'turn') {
      const t = state.draft.table(item.id);
      if (t) state.draft.turnTable(item.id, Math.atan2(world[1] - t.y, world[0] - t.x));
    }
    mapView.setMap(state.draft.map, { selected: state.selected, problems: [], editing: true });
  },
  onItemUp: () => {
    state.draft.dropCheckpointIfUnchanged();
    renderDraft();
    scheduleValidate();
  },
  onSelect: (item) => {
    if (state.editing && (item.kind === 'table' || item.kind === 'tag')) {
      if ((state.selected?.kind !== item.kind || state.selected?.id !== item.id) && !applyPendingEdits()) return;
      state.selected = item;
      renderDraft();
    } else if (item.kind === 'table') {
      const t = state.map?.tables?.find((x) => x.number === item.id);
      if (t) showBanner('info', `Table ${t.number}`, `at x ${t.x.toFixed(2)} m, y ${t.y.toFixed(2)} m; sign faces ${Math.round((t.sign_yaw || 0) * DEG)}°.`);
    }
  },
  onMapClick: (world) => {
    if (state.pickPoseFor) {
      const form = state.pickPoseFor;
      form.x.value = world[0].toFixed(2);
      form.y.value = world[1].toFixed(2);
      state.pickPoseFor = null;
      svg.classList.remove('picking');
      return;
    }
    if (!state.editing) return;
    if (!applyPendingEdits()) return;
    if (state.tool === 'add-table') {
      const t = state.draft.addTable(world[0], world[1]);
      state.selected = { kind: 'table', id: t.number };
      setTool('select');
    } else if (state.tool === 'add-tag') {
      const g = state.draft.addTag(world[0], world[1]);
      state.selected = { kind: 'tag', id: g.uid };
    } else {
      state.selected = null;
    }
    renderDraft();
    scheduleValidate();
  },
});

$('#fit').addEventListener('click', () => mapView.fit());
svg.addEventListener('click', (e) => {
  const g = e.target.closest?.('.robot');
  const card = g && state.robots.get(g.dataset.robot)?.card;
  if (card) { card.scrollIntoView({ behavior: 'smooth', block: 'start' }); card.classList.add('flash'); setTimeout(() => card.classList.remove('flash'), 1200); }
});
$('#zoom-in').addEventListener('click', () => mapView.zoom(1.4));
$('#zoom-out').addEventListener('click', () => mapView.zoom(1 / 1.4));

async function loadMap() {
  try {
    const { data, etag } = await api.get('/api/map');
    data.version = data.version ?? etag;
    state.map = data;
    document.body.dataset.mapVersion = String(data.version);
    if (!state.editing) mapView.setMap(data);
    else loadSignSheets();   // a saved edit may have added or removed tables
    svg.dataset.tables = String((data.tables || []).length);
  } catch (err) {
    if (err.status === 401) { showBanner('info', 'Log in to see the map.', 'This restaurant requires a login even to look.'); $('#login-dialog').showModal(); }
    else showError(err, 'Could not load the map');
  }
}

// ---------------------------------------------------------------------------------------------
// Editing
function setTool(tool) {
  state.tool = tool;
  for (const b of document.querySelectorAll('.tool')) b.setAttribute('aria-pressed', String(b.dataset.tool === tool));
  svg.dataset.tool = tool;
}
for (const b of document.querySelectorAll('.tool')) b.addEventListener('click', () => setTool(b.dataset.tool));

function startEditing(draft = null) {
  if (!canEdit() || !state.map) return;
  state.editing = true;
  state.draft = draft || new MapDraft(state.map);
  state.selected = null;
  state.problems = [];
  document.body.classList.add('editing');
  $('#edit-tools').hidden = false;
  $('#rebase').hidden = true;
  $('#editor-panel').hidden = false;
  $('#edit-toggle').textContent = 'Stop editing';
  setTool('select');
  fillPantryForms();
  renderDraft();
  loadSignSheets();
}

// A 0.30 m sign at 300 dpi is 3543 px: two fill a sheet's pixel budget, so the server plans the sheets.
async function loadSignSheets() {
  const box = $('#sign-sheets .links');
  try {
    const { data } = await api.get('/api/signs/sheets');
    box.replaceChildren();
    box.classList.remove('muted');
    (data.sheets || []).forEach((sheet, i) => {
      if (i) box.append(' · ');
      const a = document.createElement('a');
      a.href = sheet.url;
      a.target = '_blank';
      a.rel = 'noopener';
      a.textContent = `sheet ${i + 1} (table${sheet.tables.length > 1 ? 's' : ''} ${sheet.tables.join(', ')}`
        + (sheet.dpi !== data.dpi ? `, ${sheet.dpi} dpi` : '') + ')';
      box.append(a);
    });
    if (!(data.sheets || []).length) box.textContent = 'the map has no tables yet';
  } catch (err) {
    box.textContent = `not available: ${err.message || err}`;
  }
}

function stopEditing(force = false) {
  if (!force && state.draft?.dirty && !confirm('Stop editing and throw away your unsaved changes?')) return;
  state.editing = false;
  state.draft = null;
  state.selected = null;
  document.body.classList.remove('editing');
  $('#edit-tools').hidden = true;
  $('#editor-panel').hidden = true;
  $('#edit-toggle').textContent = 'Edit map';
  mapView.showPreviewPoints([]);
  if (state.map) mapView.setMap(state.map);
}

$('#edit-toggle').addEventListener('click', () => (state.editing ? stopEditing() : startEditing()));
$('#undo').addEventListener('click', () => undoRedo('undo'));
$('#redo').addEventListener('click', () => undoRedo('redo'));
$('#rebase').addEventListener('click', async () => {
  try {
    await loadMap();
    if (!applyPendingEdits()) return;
    const { conflicts, notes } = state.draft.rebase(state.map);
    // The selected item may have been renumbered or removed on their map.
    if (state.selected && !(state.selected.kind === 'table' ? state.draft.table(state.selected.id) : state.draft.tag(state.selected.id))) state.selected = null;
    $('#selection-form').dataset.key = '';
    fillPantryForms();
    $('#rebase').hidden = true;
    state.problems = [];
    renderDraft();
    scheduleValidate();
    const lines = [...conflicts, ...notes].map((m) => ({ message: m }));
    showBanner(conflicts.length ? 'error' : notes.length ? 'info' : 'ok', `Your changes are now on version ${state.map.version}, with theirs.`,
      conflicts.length ? 'You both changed the same things, listed below: check each one before saving.'
        : notes.length ? 'Check the map, then save.' : 'Only what you changed was carried over. Check the map, then save.', lines);
  } catch (err) { showError(err, 'Could not load the newer map'); }
});
$('#discard').addEventListener('click', () => {
  $('#rebase').hidden = true;
  if (state.draft?.dirty && !confirm('Throw away all unsaved changes?')) return;
  state.draft.reset(state.map); state.selected = null; state.problems = []; renderDraft();
});
// The map from the keyboard: tables (and tags while editing) take focus with Tab; Enter or Space
// selects the focused one (its form opens, or its details are shown); arrow keys move the selected
// item 5 cm (1 cm with Shift), Delete removes it. The map could only be used with a pointer.
svg.addEventListener('keydown', (e) => {
  const g = e.target.closest?.('.item');
  if (!g) return;
  const item = { kind: g.dataset.kind, id: g.dataset.kind === 'tag' ? g.dataset.uid : Number(g.dataset.number) };
  state.keysToMap = true;
  if (e.key === 'Enter' || e.key === ' ') { e.preventDefault(); mapView.hooks.onSelect(item); return; }
  const step = e.shiftKey ? 0.01 : 0.05;
  const arrows = { ArrowLeft: [-step, 0], ArrowRight: [step, 0], ArrowUp: [0, step], ArrowDown: [0, -step] };
  const s = state.selected;
  if (!state.editing || !arrows[e.key] || !s || s.kind !== item.kind || String(s.id) !== String(item.id)) return;
  e.preventDefault();
  const obj = s.kind === 'tag' ? state.draft.tag(s.id) : state.draft.table(s.id);
  if (!obj) return;
  const [dx, dy] = arrows[e.key];
  const [x, y] = [obj.x + dx, obj.y + dy];
  state.draft.change(() => (s.kind === 'tag' ? state.draft.moveTag(s.id, x, y) : state.draft.moveTable(s.id, x, y)), `move ${s.kind} ${s.id}`);
  renderDraft();
  scheduleValidate();
});
svg.addEventListener('focusin', () => { state.keysToMap = true; });

document.addEventListener('keydown', (e) => {
  if (!state.editing || e.target.closest('input, textarea, select')) return;
  if ((e.ctrlKey || e.metaKey) && e.key.toLowerCase() === 'z') { e.preventDefault(); undoRedo(e.shiftKey ? 'redo' : 'undo'); }
  else if ((e.ctrlKey || e.metaKey) && e.key.toLowerCase() === 'y') { e.preventDefault(); undoRedo('redo'); }
  // Only when the person's last touch was on the map: Backspace just after pressing a form's
  // Apply button (the form is redrawn, focus falls to the page) meant nothing, yet deleted the table.
  else if ((e.key === 'Delete' || e.key === 'Backspace') && state.selected && state.keysToMap) { e.preventDefault(); deleteSelected(); }
});

state.keysToMap = true;
svg.addEventListener('pointerdown', () => { state.keysToMap = true; });
document.addEventListener('pointerdown', (e) => { if (!e.target.closest?.('#map')) state.keysToMap = false; }, true);
document.addEventListener('focusin', (e) => { if (!e.target.closest?.('#map')) state.keysToMap = false; });

function undoRedo(which) {
  const what = state.draft?.[which]();
  if (!what) return;
  if (state.selected && !(state.selected.kind === 'table' ? state.draft.table(state.selected.id) : state.draft.tag(state.selected.id))) state.selected = null;
  fillPantryForms();   // else the form keeps the undone values and the next Apply puts them back
  renderDraft();
  scheduleValidate();
  showBanner('ok', `${which === 'undo' ? 'Undone' : 'Redone'}: ${what}.`);
}

function deleteSelected() {
  const s = state.selected;
  if (!s) return;
  if (s.kind === 'table') state.draft.deleteTable(s.id);
  else state.draft.deleteTag(s.id);
  state.selected = null;
  renderDraft();
  scheduleValidate();
}

function renderDraft() {
  const d = state.draft;
  if (!d) return;
  mapView.setMap(d.map, { selected: state.selected, problems: state.problems, editing: true });
  $('#draft-version').textContent = String(d.version);
  const changes = d.summary();
  $('#draft-status').textContent = changes.length ? `Unsaved: ${changes.join('; ')}.` : 'No changes yet. Drag a table to move it, use its round handle to turn it, or pick a tool above.';
  $('#undo').disabled = d.undoStack.length === 0;
  $('#redo').disabled = d.redoStack.length === 0;
  $('#draft-problems').replaceChildren(...state.problems.map((p) => {
    const li = document.createElement('li'); li.textContent = problemText(p); return li;
  }));
  renderSelectionForm();
  // A value typed but not applied counts: a check's answer re-rendering the draft disabled Save under it.
  $('#save').disabled = !d.dirty && !formHasPendingEdits($('#selection-form form')) && !formHasPendingEdits($('#pantry-form'));
}

function field(name, labelText, value, attrs = {}) {
  const l = document.createElement('label');
  l.textContent = labelText + ' ';
  const i = document.createElement('input');
  i.name = name;
  i.value = value ?? '';
  i.defaultValue = i.value;   // what was shown: an untouched field is told apart by it
  for (const [k, v] of Object.entries({ type: 'text', inputmode: 'decimal', ...attrs })) if (v != null) i.setAttribute(k, v);
  l.appendChild(i);
  return l;
}

function renderSelectionForm() {
  const box = $('#selection-form');
  const s = state.selected;
  // Rebuild only when the selection or its stored values changed, never under a person's typing
  // (a validation answer arriving re-renders the draft).
  const obj = s && (s.kind === 'table' ? state.draft.table(s.id) : state.draft.tag(s.id));
  const key = s && obj ? `${s.kind}:${JSON.stringify(obj)}` : '';
  if (key && key === box.dataset.key && box.firstChild) return;
  box.dataset.key = key;
  box.replaceChildren();
  if (!s) return;
  const form = document.createElement('form');
  form.className = 'grid-form selection';
  form.noValidate = true; // our own messages say what is wrong, in words
  if (s.kind === 'table') {
    const t = state.draft.table(s.id);
    if (!t) return;
    form.dataset.table = String(t.number);
    form.append(
      Object.assign(document.createElement('h3'), { textContent: `Table ${t.number}` }),
      field('number', 'Number', t.number, { inputmode: 'numeric', required: '' }),
      field('x', 'x (m)', t.x), field('y', 'y (m)', t.y),
      field('radius', 'Radius (m)', t.radius),
      field('sign_yaw', 'Sign faces (°)', Math.round((t.sign_yaw || 0) * DEG)),
      field('sign_height', 'Sign height (m)', t.sign_height),
      field('sign_diameter', 'Sign diameter (m, blank = map default)', t.sign_diameter ?? ''),
      field('sign_colour', 'Colour on this map (display only; printed signs are always violet)', t.sign_colour ?? '', { inputmode: null, placeholder: '#7a3cc8' }),
    );
  } else {
    const g = state.draft.tag(s.id);
    if (!g) return;
    form.dataset.tag = g.uid;
    form.append(
      Object.assign(document.createElement('h3'), { textContent: `Tag ${g.uid}` }),
      field('uid', 'UID (hex, as printed on the tag)', g.uid, { inputmode: null, pattern: '[0-9A-Fa-f]{2,32}', required: '' }),
      field('x', 'x (m)', g.x), field('y', 'y (m)', g.y),
    );
  }
  const row = document.createElement('div');
  row.className = 'row';
  if (s.kind === 'table' && state.draft.base.tables?.some((x) => x.number === s.id)) {
    row.appendChild(Object.assign(document.createElement('a'), { className: 'btn', href: `/api/signs/${s.id}.png?size=1024`, target: '_blank', rel: 'noopener', textContent: 'Printable sign' }));
  }
  row.append(
    Object.assign(document.createElement('button'), { className: 'btn primary', textContent: 'Apply', type: 'submit' }),
    Object.assign(document.createElement('button'), { className: 'btn danger', textContent: 'Delete', type: 'button', onclick: deleteSelected }),
  );
  form.appendChild(row);
  form.addEventListener('submit', (e) => { e.preventDefault(); applySelectionForm(form); });
  box.appendChild(form);
}

// Values typed in the selection form (or the pantry form) but not applied yet: the person means
// them, so a Save or picking another item applies them first; one that cannot be applied stops
// the action with the form's own message (a tester's typed radius was dropped without a word, and
// the form went on showing it next to "Saved").
function formHasPendingEdits(form) {
  return !!form && [...form.elements].some((i) => i.name && 'defaultValue' in i && i.value !== i.defaultValue);
}
function applyPendingEdits() {
  const form = $('#selection-form form');
  if (formHasPendingEdits(form) && state.selected && !applySelectionForm(form)) return false;
  const pf = $('#pantry-form');
  if (state.draft?.map.pantry && formHasPendingEdits(pf) && !applyPantryForm(pf)) return false;
  return true;
}

// A blank field is not 0: Number('') is, and a cleared x moved a table to the origin.
// The fields are text inputs: a number input in Chromium read a typed "5,2" as 52 (a thousands
// separator). Only a plain decimal number counts; a decimal comma gets its own advice.
const PLAIN_NUMBER = /^[+-]?(\d+\.?\d*|\.\d+)$/;
const typedNumber = (v) => { const t = String(v ?? '').trim(); return PLAIN_NUMBER.test(t) ? Number(t) : NaN; };
const hasDecimalComma = (v) => /^\s*[+-]?\d*,\d+\s*$/.test(String(v ?? ''));
const numberAdvice = (v, otherwise) => (hasDecimalComma(v) ? `Use a point for decimals: ${String(v).trim().replace(',', '.')}, not ${String(v).trim()}.` : otherwise);
const FIELD_WORDS = { x: 'x', y: 'y', radius: 'Radius', sign_height: 'Sign height', sign_yaw: 'Sign direction', sign_diameter: 'Sign diameter',
  sign_colour: 'Map colour', number: 'Number' };

function applySelectionForm(form) {
  const s = state.selected;
  if (!s) return false;
  clearFormErrors(form);
  const f = Object.fromEntries(new FormData(form));
  if (s.kind === 'table') {
    const number = typedNumber(f.number);
    if (!Number.isInteger(number) || number < 1 || number > 999) return formError(form, 'number', 'A table number is a whole number from 1 to 999.', 'Type the number printed on its sign.');
    if (f.sign_colour.trim() !== '' && !/^#[0-9a-fA-F]{6}$/.test(f.sign_colour.trim())) return formError(form, 'sign_colour', 'A map colour is written like #7a3cc8.', 'Leave it blank for the standard colour.');
    if (number !== s.id && state.draft.table(number)) return formError(form, 'number', `Table ${number} already exists.`, 'Pick another number, or renumber the other table first.');
    const before = state.draft.table(s.id);
    // The sign's direction is shown in whole degrees: an untouched field keeps the stored radians.
    const yawUntouched = form.elements.sign_yaw && f.sign_yaw === form.elements.sign_yaw.defaultValue;
    const fields = {
      number, x: typedNumber(f.x), y: typedNumber(f.y), radius: typedNumber(f.radius), sign_height: typedNumber(f.sign_height),
      sign_yaw: yawUntouched && before ? before.sign_yaw : Math.round((typedNumber(f.sign_yaw) / DEG) * 1e4) / 1e4,
      sign_diameter: f.sign_diameter.trim() === '' ? null : typedNumber(f.sign_diameter),
      sign_colour: f.sign_colour.trim() === '' ? null : f.sign_colour.trim(),
    };
    for (const k of ['x', 'y', 'radius', 'sign_height', 'sign_yaw']) {
      if (!Number.isFinite(fields[k])) return formError(form, k, `"${FIELD_WORDS[k]}" is not a number.`, numberAdvice(f[k], 'Type a number (metres, or degrees for the sign).'));
    }
    if (fields.sign_diameter !== null && !Number.isFinite(fields.sign_diameter)) return formError(form, 'sign_diameter', '"Sign diameter" is not a number.', numberAdvice(f.sign_diameter, 'Type the printed diameter in metres, or leave it blank.'));
    // What the service would refuse in developer words ("Input should be greater than 0"), and an
    // SVG circle cannot have a negative radius.
    if (fields.radius <= 0) return formError(form, 'radius', 'A table\'s radius is more than 0 m.', 'Type half its width in metres, e.g. 0.45.');
    if (fields.sign_height < 0) return formError(form, 'sign_height', 'A sign\'s height is 0 m or more.', 'Type the height of the sign\'s centre above the floor, in metres.');
    if (fields.sign_diameter !== null && fields.sign_diameter <= 0) return formError(form, 'sign_diameter', 'A sign\'s diameter is more than 0 m.', 'Type the printed diameter in metres, or leave it blank.');
    state.draft.updateTable(s.id, fields);
    state.selected = { kind: 'table', id: number };
  } else {
    const uid = String(f.uid).trim().toUpperCase();
    if (!/^[0-9A-F]{2,32}$/.test(uid)) return formError(form, 'uid', 'A tag UID is hexadecimal (0-9, A-F).', 'Copy it from the tag or the reader.');
    if (uid !== s.id && state.draft.tag(uid)) return formError(form, 'uid', `Tag ${uid} is already on the map.`, 'Each tag can be placed only once.');
    const x = typedNumber(f.x), y = typedNumber(f.y);
    if (!Number.isFinite(x) || !Number.isFinite(y)) return formError(form, Number.isFinite(x) ? 'y' : 'x', 'A tag needs x and y in metres.', numberAdvice(Number.isFinite(x) ? f.y : f.x, 'Type both numbers; a blank field is not 0.'));
    state.draft.updateTag(s.id, { uid, x, y });
    state.selected = { kind: 'tag', id: uid };
  }
  clearBanner('form');
  renderDraft();
  scheduleValidate();
  return true;
}

let validateTimer = null;
function scheduleValidate() {
  clearTimeout(validateTimer);
  validateTimer = setTimeout(runValidate, 350);
}

async function runValidate() {
  const d = state.draft;
  if (!d) return null;
  // The answer is about the draft as it was sent. If it has changed since (an undo, another drag,
  // a save that reset it), the answer is stale: showing it would circle problems that are gone
  // (or hide new ones); the change has scheduled its own check.
  const sent = JSON.stringify(d.map);
  const epoch = state.sessionEpoch;
  const current = () => state.draft === d && JSON.stringify(d.map) === sent;
  try {
    const res = await d.validate();
    clearBanner('network');
    if (current()) { state.problems = res.problems; renderDraft(); }
    return res;
  } catch (err) {
    if (err.status === 422) {
      if (current()) { state.problems = err.problems; renderDraft(); }
      return { ok: false, problems: err.problems };
    }
    if (err.status === 401) { sessionEnded(epoch); return null; }   // reads need a login on this site
    showError(err, 'Could not check the map');
    return null;
  }
}

// A typed value is an edit: Save (which applies it) is offered before Apply is pressed.
for (const f of ['#selection-form', '#pantry-form']) $(f).addEventListener('input', () => { if (state.draft) $('#save').disabled = false; });

$('#check').addEventListener('click', async () => {
  if (!applyPendingEdits()) return;
  const res = await runValidate();
  if (res?.ok) showBanner('ok', 'The map is fine.', 'Save it to make it the active version.');
  else if (res) showBanner('error', `The map has ${res.problems.length} problem(s).`, 'Fix them before saving; they are circled in red.', res.problems);
});

$('#save').addEventListener('click', async () => {
  const d = state.draft;
  if (!d || !applyPendingEdits()) return;
  if (!d.dirty) return;
  const res = await runValidate();
  if (!res) return;
  if (!res.ok) {
    showBanner('error', 'Not saved: the map has problems.', 'Fix the problems circled in red, then save again.', res.problems);
    return;
  }
  $('#save').disabled = true;
  // The service announces the new version on the stream while this save is still loading it;
  // that announcement is this save, not someone else's (see onMapChanged).
  state.saving = true;
  const epoch = state.sessionEpoch;
  try {
    const message = d.summary().join('; ');
    const { version } = await d.save(message);
    await loadMap();
    state.draft.reset(state.map);
    state.problems = [];
    $('#selection-form').dataset.key = '';   // rebuild the form from the saved map
    fillPantryForms();
    renderDraft();
    $('#rebase').hidden = true;
    showBanner('ok', `Saved as version ${version ?? state.map.version}.`, 'The robots use it from now on.');
  } catch (err) {
    if (err.status === 409 || err.status === 412) {
      const cur = err.body?.current_version;
      showBanner('error', `Not saved: someone else saved the map first${cur != null ? ` (version ${cur}; you started from ${d.version})` : ''}.`,
        'Nothing was lost. Press "Put my changes on their map" to carry your changes over, check them and save; or "Discard changes" to start again from theirs.');
      $('#rebase').hidden = false;
    } else if (err.status === 422) {
      state.problems = err.problems;
      renderDraft();
      showError(err, 'Not saved');
    } else if (err.status === 401) {
      sessionEnded(epoch);
    } else showError(err, 'Not saved');
  } finally {
    state.saving = false;
    $('#save').disabled = !state.draft?.dirty;
    const later = state.announcedVersion;
    state.announcedVersion = undefined;
    if (later !== undefined) onMapChanged(later);  // a version saved by someone else meanwhile
  }
});

function fillPantryForms() {
  const p = state.draft?.map.pantry;
  const pf = $('#pantry-form');
  if (p) {
    pf.x.value = p.x; pf.y.value = p.y; pf.yaw.value = Math.round((p.yaw || 0) * DEG); pf.width.value = p.width; pf.depth.value = p.depth;
    // What is shown counts as untouched: an untouched angle keeps its radians (see applyPantryForm),
    // and a changed field is a pending edit (see applyPendingEdits).
    for (const k of ['x', 'y', 'yaw', 'width', 'depth']) pf[k].defaultValue = pf[k].value;
    // The grid goes on the floor in front of the pantry's service face by default.
    const a = pantryApproach(p);
    const gf = $('#grid-form');
    gf.x0.value = a.x0.toFixed(2); gf.x1.value = a.x1.toFixed(2);
    gf.y0.value = a.y0.toFixed(2); gf.y1.value = a.y1.toFixed(2);
  }
}

$('#pantry-form').addEventListener('submit', (e) => { e.preventDefault(); applyPantryForm(e.target); });
function applyPantryForm(form) {
  clearFormErrors(form);
  const f = Object.fromEntries(new FormData(form));
  const p = state.draft.map.pantry;
  const yawUntouched = p && f.yaw === form.yaw.defaultValue;
  const fields = { x: typedNumber(f.x), y: typedNumber(f.y), yaw: yawUntouched ? p.yaw : Math.round((typedNumber(f.yaw) / DEG) * 1e4) / 1e4,
                   width: typedNumber(f.width), depth: typedNumber(f.depth) };
  if (!Object.values(fields).every(Number.isFinite) || fields.width <= 0 || fields.depth <= 0) {
    const bad = Object.entries(fields).find(([k, v]) => !Number.isFinite(v) || ((k === 'width' || k === 'depth') && v <= 0));
    return formError(form, bad?.[0], 'The pantry needs a position and a positive width and depth.', numberAdvice(f[bad?.[0]], 'Type numbers in metres.'));
  }
  clearBanner('form');
  state.draft.updatePantry(fields);
  fillPantryForms();   // what is shown is what the draft holds (and counts as untouched again)
  renderDraft();
  scheduleValidate();
  return true;
}

function gridRequest() {
  const f = Object.fromEntries(new FormData($('#grid-form')));
  // A blank corner is not 0 (the preview showed 1540 tags from x = 0).
  return { x0: typedNumber(f.x0), y0: typedNumber(f.y0), x1: typedNumber(f.x1), y1: typedNumber(f.y1), spacing: typedNumber(f.spacing) / 100 };
}
// The limits of POST /api/tags/grid (GridSpec's spacing, tags.MAX_GRID_TAGS): the preview says what
// the server would refuse instead of showing nothing.
const GRID_SPACING_M = [0.028, 5.0];
const GRID_MAX_TAGS = 2000;
function gridProblem(g) {
  const gf = $('#grid-form');
  clearFormErrors(gf);
  const bad = ['x0', 'y0', 'x1', 'y1'].filter((k) => !Number.isFinite(g[k])).concat(g.spacing > 0 ? [] : ['spacing']);
  if (bad.length) {
    for (const k of bad) gf.elements[k].setAttribute('aria-invalid', 'true');
    return ['The grid needs its four corners and a spacing.', numberAdvice(gf.elements[bad[0]].value, 'Type numbers (a blank corner is not 0); spacing in centimetres.')];
  }
  if (g.spacing < GRID_SPACING_M[0] || g.spacing > GRID_SPACING_M[1]) return [`A spacing of ${(g.spacing * 100).toFixed(1)} cm is not allowed.`, 'Use 2.8 to 500 cm (no closer than one tag).'];
  const n = (Math.floor(Math.abs(g.x1 - g.x0) / g.spacing + 1e-9) + 1) * (Math.floor(Math.abs(g.y1 - g.y0) / g.spacing + 1e-9) + 1);
  if (n > GRID_MAX_TAGS) return [`That grid has ${n} tags, more than ${GRID_MAX_TAGS} at once.`, 'Use a larger spacing or a smaller area.'];
  return null;
}
// Grid points that land on a tag already on the map: two 2.8 cm tags cannot share a spot (the
// default corners lay over the seeded pantry grid, and Generate stacked 266 tags on it).
const TAG_SIZE_M = 0.028;
function gridClashes(pts) {
  const tags = state.draft?.map.tags || [];
  const out = new Set();
  pts.forEach(([x, y], i) => { if (tags.some((t) => Math.hypot(t.x - x, t.y - y) < TAG_SIZE_M)) out.add(i); });
  return out;
}
$('#grid-preview').addEventListener('click', () => {
  const g = gridRequest();
  const problem = gridProblem(g);
  if (problem) { mapView.showPreviewPoints([]); showBanner('error', ...problem); return; }
  const pts = gridPoints(g.x0, g.y0, g.x1, g.y1, g.spacing);
  const clash = gridClashes(pts);
  mapView.showPreviewPoints(pts, clash);
  if (clash.size) {
    showBanner('error', `${clash.size} of the ${pts.length} tags would land on tags already on the map (ringed in red).`,
      'Move the corners off the existing grid; "Generate tags" refuses a grid that stacks tags.');
    return;
  }
  showBanner('info', `${pts.length} tags would be added.`, 'They are shown as hollow dots. Press "Generate tags" to add them as a new version.');
});
$('#grid-form').addEventListener('submit', async (e) => {
  e.preventDefault();
  if (state.draft?.dirty) { showBanner('error', 'Save or discard your other changes first.', 'The tag grid is added as its own map version.'); return; }
  const g = gridRequest();
  const problem = gridProblem(g);
  if (problem) { showBanner('error', ...problem); return; }
  const pts = gridPoints(g.x0, g.y0, g.x1, g.y1, g.spacing);
  const clash = gridClashes(pts);
  if (clash.size) {
    mapView.showPreviewPoints(pts, clash);
    showBanner('error', `Not added: ${clash.size} of the ${pts.length} tags would land on tags already on the map (ringed in red).`,
      'Move the corners off the existing grid, then generate again.');
    return;
  }
  try {
    const { data } = await api.post('/api/tags/grid', g, { ifMatch: state.draft.version });
    mapView.showPreviewPoints([]);
    await loadMap();
    state.draft.reset(state.map);
    renderDraft();
    const n = Array.isArray(data?.added) ? data.added.length : Array.isArray(data?.tags) ? data.tags.length : null;
    showBanner('ok', `Tag grid added${n != null ? ` (${n} tags)` : ''}, version ${state.map.version}.`);
  } catch (err) { if (err.status === 422) { state.problems = err.problems; renderDraft(); } showError(err, 'Tag grid not added'); }
});

// ---------------------------------------------------------------------------------------------
// Robots
async function loadRobots() {
  try {
    const { data } = await api.get('/api/robots');
    const list = Array.isArray(data) ? data : Object.values(data || {});
    const ids = new Set();
    for (const r of list) {
      const id = String(r.id ?? r.name);
      ids.add(id);
      const rec = robotRecord(id, r.name);
      rec.mode = r.mode;
      if (r.pose && (!rec.pose || (r.pose.stamp ?? 0) >= (rec.pose.stamp ?? 0))) acceptPose(id, r.pose);
      else if (!r.pose && /lost/i.test(String(r.mode))) { rec.pose = null; refreshRobot(id); }
      else if (!r.pose && !rec.pose) refreshRobot(id);
    }
    for (const id of state.robots.keys()) if (!ids.has(id)) { state.robots.get(id).card?.remove(); state.robots.delete(id); }
    mapView.removeMissingRobots(ids);
    if (list.length === 0) $('#robots').replaceChildren(Object.assign(document.createElement('p'), { className: 'muted', textContent: 'No robots are running.' }));
    else $('#robots > p.muted')?.remove();
  } catch (err) { /* shown by the connection indicator */ }
}

function robotRecord(id, name) {
  let r = state.robots.get(id);
  if (!r) {
    r = { id, name: name || id, pose: null, receivedAt: 0, card: null, diag: null, devices: null, deviceEvents: new Map() };
    state.robots.set(id, r);
    renderRobotCards();
  }
  return r;
}

function acceptPose(id, pose) {
  const r = robotRecord(id);
  r.pose = pose;
  r.receivedAt = performance.now() / 1000;
  refreshRobot(id);
}

function refreshRobot(id) {
  const r = state.robots.get(id);
  if (!r) return;
  const age = r.pose ? performance.now() / 1000 - r.receivedAt : 0;
  const s = describeState(r.pose, { ageSec: age, mode: r.mode });
  mapView.updateRobot(id, r.pose, s.level);
  const c = r.card;
  if (!c) return;
  c.dataset.level = s.level;
  c.style.setProperty('--level', LEVEL_COLOURS[s.level]);
  $('.headline', c).textContent = s.headline;
  $('.detail', c).textContent = s.detail;
  const p = r.pose;
  $('.pose', c).textContent = p
    ? `At x ${p.x.toFixed(2)} m, y ${p.y.toFixed(2)} m, facing ${Math.round(wrapAngle(p.yaw || 0) * DEG)}° · 95 % within ${formatPlusMinus(errorBound(p))}`
    : '';
  $('.tech', c).textContent = p ? `mode ${p.mode ?? '?'}${Array.isArray(p.sources) && p.sources.length ? ` · from ${p.sources.map(sourceWords).join(', ')}` : ''}` : '';
}

function renderRobotCards() {
  const box = $('#robots');
  for (const r of state.robots.values()) {
    if (!r.card) {
      r.card = buildRobotCard(r);
      box.appendChild(r.card);
    }
    $('.set-pose', r.card).hidden = !canEdit();
    refreshRobot(r.id);
  }
}

function buildRobotCard(r) {
  const c = document.createElement('section');
  c.className = 'card robot-card';
  c.dataset.robot = r.id;
  c.innerHTML = `
    <header class="robot-head"><span class="dot"></span><h2></h2><button class="btn small centre">Show</button></header>
    <p class="headline"></p>
    <p class="detail muted"></p>
    <p class="pose"></p>
    <p class="tech muted mono"></p>
    <div class="views">
      <figure><div class="frame"><img class="camera" alt="Camera view with the signs it found" hidden><p class="img-msg">Waiting for a picture…</p></div><figcaption>Camera, with the signs it found</figcaption></figure>
      <figure><div class="frame"><img class="depth" alt="Depth view" hidden><p class="img-msg">Waiting for a picture…</p></div><figcaption>Depth (near = warm colours)</figcaption></figure>
    </div>
    <details class="why" open><summary>Why it thinks so — last fixes</summary><div class="diag"></div></details>
    <details class="devs" open><summary>Devices</summary><ul class="devices"></ul></details>
    <details class="set-pose"><summary>Set its position by hand</summary>
      <form class="grid-form">
        <label>x (m) <input name="x" type="text" inputmode="decimal" required></label>
        <label>y (m) <input name="y" type="text" inputmode="decimal" required></label>
        <label>heading (°) <input name="yaw" type="text" inputmode="decimal" required></label>
        <div class="row"><button type="button" class="btn pick">Pick on map</button><button class="btn primary">Set position</button></div>
      </form>
    </details>`;
  $('h2', c).textContent = r.name;
  $('.centre', c).addEventListener('click', () => {
    if (!r.pose) return;
    const [w, h] = mapView.size();
    mapView.view = { scale: Math.max(mapView.view.scale, 80), tx: 0, ty: 0 };
    mapView.view.tx = w / 2 - mapView.view.scale * r.pose.x;
    mapView.view.ty = h / 2 + mapView.view.scale * r.pose.y;
    mapView.userMovedView = true;
    mapView.applyView();
  });
  const form = $('.set-pose form', c);
  $('.set-pose', c).addEventListener('toggle', () => {
    if (r.pose && !form.x.value) { form.x.value = r.pose.x.toFixed(2); form.y.value = r.pose.y.toFixed(2); form.yaw.value = Math.round(r.pose.yaw * DEG); }
  });
  $('.pick', c).addEventListener('click', () => {
    state.pickPoseFor = form; svg.classList.add('picking');
    showBanner('info', `Tap the map where ${r.name} stands.`, 'Then type its heading (0° = along x, 90° = along y) and press "Set position".');
  });
  form.addEventListener('submit', async (e) => {
    e.preventDefault();
    const body = { x: typedNumber(form.x.value), y: typedNumber(form.y.value), yaw: typedNumber(form.yaw.value) / DEG };
    const bad = ['x', 'y', 'yaw'].find((k) => !Number.isFinite(typedNumber(form[k].value)));
    clearFormErrors(form);
    if (bad) { formError(form, bad, `Position not set: "${bad === 'yaw' ? 'heading' : bad}" is not a number.`, numberAdvice(form[bad].value, 'Type x and y in metres and the heading in degrees.')); return; }
    try {
      await api.post(`/api/robots/${encodeURIComponent(r.id)}/set-pose`, body);
      showBanner('ok', `${r.name}'s position set.`, 'It refines it at the next table sign.');
    } catch (err) {
      // The generic 422 advice is about saving the map ("fix the problems listed, then save again").
      if (err.status === 422) {
        showBanner('error', `Position not set: ${err.message}`,
          `${r.name} keeps the position it had. Type where it stands (x and y in metres, inside the walls) and its heading, or use "Pick on map", then press "Set position" again.`);
      } else showError(err, 'Position not set');
    }
  });
  for (const [cls, file] of [['camera', 'camera.jpg'], ['depth', 'depth.png']]) {
    const img = $(`img.${cls}`, c);
    const msg = img.parentElement.querySelector('.img-msg');
    img.addEventListener('load', () => { img.hidden = false; msg.hidden = true; msg.textContent = ''; img.dataset.loaded = String(Number(img.dataset.loaded || 0) + 1); });
    img.addEventListener('error', async () => {
      img.hidden = true;
      msg.hidden = false;
      if (!msg.textContent || msg.textContent.startsWith('Waiting')) msg.textContent = 'No picture yet (camera starting or not connected).';
      // An <img> does not say why it failed; ask once in a while for the service's reason.
      const now = Date.now();
      if (now - Number(img.dataset.askedAt || 0) < 10000) return;
      img.dataset.askedAt = String(now);
      try { await api.get(img.dataset.src); } catch (err) { if (err.message) msg.textContent = `No picture: ${err.message}.`; }
    });
    img.dataset.src = `/api/robots/${encodeURIComponent(r.id)}/${file}`;
  }
  return c;
}

let tick = 0;
function refreshImages() {
  tick += 1;
  if (document.hidden || document.body.dataset.tab !== 'map') return;
  for (const r of state.robots.values()) {
    if (!r.card) continue;
    for (const img of r.card.querySelectorAll('img[data-src]')) {
      if (img.dataset.pending === '1') continue;
      // After a failure, wait longer before each new try (2, 4, 8, then every 10 s): a camera that
      // is down is not asked every second, and each failure is a line in the browser's console.
      if (Date.now() < Number(img.dataset.retryAt || 0)) continue;
      // The depth view is computed per request on the server: refresh it less often than the camera.
      if (img.classList.contains('depth') && tick % 3 !== 0) continue;
      // Load off-screen first so the picture never flashes blank between frames.
      const next = new Image();
      img.dataset.pending = '1';
      next.onload = () => { img.src = next.src; img.dataset.pending = '0'; img.dataset.failures = '0'; img.dataset.retryAt = '0'; };
      next.onerror = () => {
        const failures = Number(img.dataset.failures || 0) + 1;
        img.dataset.failures = String(failures);
        img.dataset.retryAt = String(Date.now() + Math.min(10000, 1000 * 2 ** failures));
        img.dataset.pending = '0';
        img.dispatchEvent(new Event('error'));
      };
      next.src = `${img.dataset.src}?t=${Date.now()}`;
    }
  }
}

async function refreshDiagnostics() {
  if (document.hidden) return;
  for (const r of state.robots.values()) {
    if (!r.card) continue;
    const id = encodeURIComponent(r.id);
    try { const { data } = await api.get(`/api/robots/${id}/diagnostics`); r.diag = data; renderDiagnostics($('.diag', r.card), data, r.pose?.stamp); }
    catch (err) { $('.diag', r.card).textContent = err.status === 503 ? 'No fixes yet.' : `Not available: ${err.message}`; }
    try { const { data } = await api.get(`/api/robots/${id}/devices`); r.devices = data; renderDevices($('.devices', r.card), data, r.deviceEvents); renderHealth(); }
    catch (err) { $('.devices', r.card).replaceChildren(Object.assign(document.createElement('li'), { textContent: `Not available: ${err.message}` })); }
    refreshRobot(r.id);
  }
}

function fmt(v) {
  if (typeof v === 'number') return Number.isInteger(v) ? String(v) : v.toFixed(Math.abs(v) < 1 ? 3 : 2);
  if (Array.isArray(v)) return v.map(fmt).join(', ');
  if (v && typeof v === 'object') return Object.entries(v).map(([k, x]) => `${k} ${fmt(x)}`).join(', ');
  return String(v);
}

// Words for one fix: "table 4 (score 0.91), table 7 (0.88) · residuals 1.2 cm, 3.0 cm".
export function describeFix(f) {
  if (!f || typeof f !== 'object') return fmt(f);
  const parts = [];
  const kind = (f.kind || f.source || f.type) && sourceWords(f.kind || f.source || f.type);
  const signs = f.signs || f.numbers || f.landmarks || f.tables;
  if (Array.isArray(signs) && signs.length) {
    parts.push(signs.map((s) => (typeof s === 'object' ? `table ${s.number ?? s.table ?? '?'}${s.score != null ? ` (score ${Number(s.score).toFixed(2)})` : ''}` : `table ${s}`)).join(', '));
  }
  const tags = f.tags || f.uids;
  if (Array.isArray(tags) && tags.length) parts.push('tags ' + tags.map((t) => (typeof t === 'object' ? `${t.uid}${t.reader ? ` (${t.reader})` : ''}` : t)).join(', '));
  if (f.uid != null) parts.push(`tag ${f.uid}${f.reader ? ` under the ${f.reader} reader` : ''}`);
  if (Array.isArray(f.residuals) && f.residuals.length) parts.push('residuals ' + f.residuals.map((x) => `${(Number(x) * 100).toFixed(1)} cm`).join(', '));
  const reason = f.reason || f.why;
  if (reason) parts.push(`because ${reason}`);
  // d2 is the squared Mahalanobis distance of the fix from the prediction: said as how many times
  // its expected error it was off, which is what a waiter or a manager can weigh.
  if (Number.isFinite(Number(f.d2)) && f.d2 !== null) parts.push(`off by ${timesError(f.d2)} its expected error`);
  if (Number.isFinite(f.x) && Number.isFinite(f.y)) parts.push(`→ (${f.x.toFixed(2)}, ${f.y.toFixed(2)}) m`);
  const shown = new Set(['kind', 'source', 'type', 'signs', 'numbers', 'landmarks', 'tables', 'tags', 'uids', 'uid', 'reader', 'residuals',
    'reason', 'why', 't', 'stamp', 'cov', 'x', 'y', 'd2']);
  for (const [k, v] of Object.entries(f)) if (!shown.has(k) && v != null && typeof v !== 'object') parts.push(`${k.replaceAll('_', ' ')} ${fmt(v)}`);
  return `${kind ? kind + ': ' : ''}${parts.join(' · ') || fmt(f)}`;
}

// The estimator's diagnostics (backend/localization/estimator.py + pipeline): fixes it used, the
// measurements it refused and why, counts, events. Times are shown relative to the robot's clock.
function ago(t, now) {
  if (!Number.isFinite(Number(t)) || !Number.isFinite(Number(now))) return '';
  const s = Math.max(0, Number(now) - Number(t));
  return s < 1 ? 'just now' : s < 90 ? `${Math.round(s)} s ago` : `${Math.round(s / 60)} min ago`;
}

const words = (k) => String(k).replaceAll('_', ' ');

// The estimator's measurement kinds in the staff's words.
const SOURCE_WORDS = { landmark: 'table sign', landmarks: 'table signs', multi_landmark: 'several table signs', trilateration: 'three table signs',
  rfid: 'floor tag', tag: 'floor tag', odometry: 'wheels', wheels: 'wheels', gyro: 'gyro', bearing: 'sign bearings', set_pose: 'set by hand' };
export function sourceWords(k) { return SOURCE_WORDS[String(k).toLowerCase()] || words(k); }

const timesError = (d2) => `${Math.sqrt(Math.max(0, Number(d2))).toFixed(1)}×`;
const REASON_WORDS = { gate: 'did not agree with the estimate' };

// The estimator's details say "d2=12.3" or "d2=12.3 > 9.2" (squared Mahalanobis distance and the
// gate): in words, how many times its expected error the measurement was off, and the limit.
function detailWords(detail) {
  return String(detail).replace(/d2=([\d.]+)(?:\s*>\s*([\d.]+))?/, (_, d2, limit) =>
    `off by ${timesError(d2)} its expected error${limit ? ` (at most ${timesError(limit)} is taken)` : ''}`);
}

export function describeRejection(r, now) {
  const what = sourceWords(r.kind || 'measurement');
  const why = REASON_WORDS[r.reason] || words(r.reason || 'refused');
  return `${what}: ${why}${r.detail ? ` — ${detailWords(r.detail)}` : ''}${r.t != null ? ` (${ago(r.t, now)})` : ''}`;
}

function renderDiagnostics(box, d, now) {
  box.replaceChildren();
  if (!d || typeof d !== 'object') { box.textContent = 'No fixes yet.'; return; }
  now = Number.isFinite(Number(now)) ? now : d.t;
  const add = (title, lines, cls) => {
    if (!lines.length) return;
    const ul = document.createElement('ul');
    ul.className = cls;
    ul.replaceChildren(...lines.map((l) => Object.assign(document.createElement('li'), { textContent: l })));
    box.append(Object.assign(document.createElement('h3'), { textContent: title }), ul);
  };
  const used = new Set(['robot', 't', 'mode']);
  const list = (...keys) => { for (const k of keys) if (Array.isArray(d[k])) { used.add(k); return d[k]; } return []; };
  const fixes = list('fixes', 'last_fixes');
  add('Fixes it used (newest first)', fixes.slice(-6).reverse().map((f) => `${describeFix(f)}${f.t != null ? ` (${ago(f.t, now)})` : ''}`), 'fixes');
  if (d.signs_in_view != null) { used.add('signs_in_view'); box.append(Object.assign(document.createElement('p'), { className: 'signs-in-view', textContent: `Table signs in view now: ${d.signs_in_view}` })); }
  const rej = list('recent_rejections', 'rejections');
  add('Refused — and why', rej.slice(-6).reverse().map((r) => describeRejection(r, now)), 'rejected');
  const counts = [];
  if (d.accepted && typeof d.accepted === 'object') used.add('accepted');
  if (d.accepted && typeof d.accepted === 'object' && Object.keys(d.accepted).length) { counts.push('used: ' + Object.entries(d.accepted).map(([k, n]) => `${sourceWords(k)} ${n}`).join(', ')); }
  if (d.rejected && typeof d.rejected === 'object' && !Array.isArray(d.rejected)) {
    used.add('rejected');
    const r = Object.entries(d.rejected);
    if (r.length) counts.push('refused: ' + r.map(([k, n]) => { const [kind, why] = k.split(':'); return `${sourceWords(kind)}${why ? ` (${words(why)})` : ''} ${n}`; }).join(', '));
  } else if (Array.isArray(d.rejected)) {
    used.add('rejected');
    add('Refused — and why', d.rejected.slice(-6).reverse().map((r) => describeRejection(r, now)), 'rejected');
  }
  add('Counts', counts, 'counts');
  const events = list('events');
  add('Events', events.slice(-4).reverse().map((e) => {
    const extra = Object.entries(e).filter(([k]) => k !== 't' && k !== 'event').map(([k, v]) => `${words(k)} ${fmt(v)}`).join(', ');
    return `${words(e.event || e.kind || 'event')}${extra ? ` (${extra})` : ''}${e.t != null ? ` — ${ago(e.t, now)}` : ''}`;
  }), 'events');
  // Device faults: the latest per device, so a chattering sensor does not flood the panel.
  const latest = new Map();
  for (const f of list('faults')) if (f && typeof f === 'object') latest.set(f.device ?? '?', f);
  const problems = [...latest.values()].sort((x, y) => (y.t ?? 0) - (x.t ?? 0)).slice(0, 6)
    .map((f) => `${words(f.device ?? 'device')}: ${f.message ?? fmt(f)}${f.t != null ? ` (${ago(f.t, now)})` : ''}`);
  add('Device problems (latest of each)', [...problems, ...list('warnings').map(String)], 'rejected');
  const rest = Object.entries(d).filter(([k, v]) => !used.has(k) && v != null && !(Array.isArray(v) && v.length > 12));
  if (rest.length) {
    const more = document.createElement('details');
    more.append(Object.assign(document.createElement('summary'), { textContent: 'Technical details' }));
    const dl = document.createElement('dl');
    for (const [k, v] of rest) dl.append(Object.assign(document.createElement('dt'), { textContent: words(k) }), Object.assign(document.createElement('dd'), { textContent: fmt(v) }));
    more.appendChild(dl);
    box.appendChild(more);
  }
}

// One line per device: its reported health, plus the latest event the stream told of it (a
// fault, a recovery) with how often it came lately. The stream's events used to be prepended one
// line each, up to ~70 red lines over the 7 real ones until the next refresh wiped them.
const DEVICE_EVENT_WINDOW_S = 30;
const MAX_DEVICE_LINES = 24;
function renderDevices(ul, devices, events = new Map()) {
  const entries = Array.isArray(devices) ? devices.map((d) => [d.name || d.device, d]) : Object.entries(devices?.devices || devices || {});
  const now = performance.now() / 1000;
  for (const [k, e] of events) if (now - e.at > DEVICE_EVENT_WINDOW_S) events.delete(k);
  const names = new Set(entries.map(([n]) => String(n)));
  for (const k of events.keys()) if (!names.has(k)) entries.push([k, null]);
  ul.replaceChildren(...entries.slice(0, MAX_DEVICE_LINES).map(([name, d]) => {
    const e = events.get(String(name));
    const s = d ? describeDevice(name, d) : { ok: true, text: String(name).replaceAll('_', ' ') };
    let text = s.text, ok = s.ok;
    if (e) {
      const seen = Math.round(now - e.at);
      text += ` · latest event: ${e.status}${e.message ? ' — ' + e.message : ''} (${seen < 2 ? 'just now' : `${seen} s ago`}`
        + `${e.count > 1 ? `; ${e.count} times in the last ${DEVICE_EVENT_WINDOW_S} s` : ''})`;
      if (!e.ok) ok = false;
    }
    const li = Object.assign(document.createElement('li'), { textContent: text });
    li.dataset.device = String(name);
    li.className = ok ? 'ok' : 'bad';
    return li;
  }));
  if (!entries.length) ul.replaceChildren(Object.assign(document.createElement('li'), { textContent: 'No devices reported.' }));
}

// ---------------------------------------------------------------------------------------------
// WebSocket: live poses, map changes, device events. Reconnects with backoff; REST polling covers gaps.
function connectWs() {
  const url = `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/api/ws`;
  let ws;
  try { ws = new WebSocket(url); } catch { scheduleReconnect(); return; }
  state.ws = ws;
  ws.onopen = () => {
    state.wsBackoff = 500;
    setConnection('live', 'Live');
    clearBanner('network');   // "Cannot reach the service" is over
    // Whatever happened while the socket was down (a save, a restart, a restore) was not announced:
    // read the map and the robots again (a tester's page showed a restored-away version for good).
    if (state.wsOpened) resync();
    state.wsOpened = true;
  };
  ws.onmessage = (ev) => {
    let msg;
    try { msg = JSON.parse(ev.data); } catch { return; }
    if (msg.type === 'pose' && msg.robot !== undefined) acceptPose(String(msg.robot), msg);
    else if (msg.type === 'map') onMapChanged(msg.version);
    else if (msg.type === 'device') onDeviceEvent(msg);
    else if (msg.type === 'lost' && msg.robot !== undefined) onLost(String(msg.robot));
  };
  ws.onclose = () => { setConnection('down', 'Reconnecting…'); scheduleReconnect(); };
  ws.onerror = () => ws.close();
}
function scheduleReconnect() {
  setTimeout(connectWs, state.wsBackoff);
  state.wsBackoff = Math.min(state.wsBackoff * 2, 10000);
}
function setConnection(s, text) { const c = $('#connection'); c.dataset.state = s; c.textContent = text; }

async function resync() {
  loadRobots();
  try {
    const { data, etag } = await api.get('/api/map');
    const version = data.version ?? etag;
    const strip = (m) => JSON.stringify({ ...m, version: undefined });
    // A restore can bring back a version number with other content: compare both.
    if (!state.map || String(version) !== String(state.map.version) || strip(data) !== strip(state.map)) onMapChanged(version, true);
  } catch { /* the connection indicator says so; the next reconnect tries again */ }
}

async function onMapChanged(version, force = false) {
  if (state.saving) { state.announcedVersion = version; return; }  // handled when the save ends
  if (!force && state.map && String(version) === String(state.map.version)) return;
  if (state.editing && state.draft?.dirty) {
    showBanner('info', `Someone saved map version ${version} while you edit version ${state.draft.version}.`,
      'Press "Put my changes on their map" to carry yours over to it before saving, or "Discard changes" to start from theirs.');
    $('#rebase').hidden = false;
    await loadMap();
    return;
  }
  await loadMap();
  if (state.editing && state.draft) { state.draft.reset(state.map); renderDraft(); }
}

// The robot's estimator dropped its pose: its last one is no longer where it is.
function onLost(id) {
  const r = robotRecord(id);
  r.pose = null;
  r.mode = 'LOST';
  refreshRobot(id);
}

function onDeviceEvent(msg) {
  const r = state.robots.get(String(msg.robot));
  if (!r?.card) return;
  const events = r.deviceEvents || (r.deviceEvents = new Map());
  const key = String(msg.device ?? 'device');
  const now = performance.now() / 1000;
  const prev = events.get(key);
  const ok = /ok|connected|recovered/i.test(String(msg.status)) && !/dis|not/i.test(String(msg.status));
  const recent = prev && now - prev.at <= DEVICE_EVENT_WINDOW_S;
  events.delete(key);   // re-inserted: the newest last
  events.set(key, { status: String(msg.status ?? ''), message: msg.message ? String(msg.message) : '', ok, at: now,
                    count: recent && !ok ? prev.count + 1 : 1 });
  while (events.size > MAX_DEVICE_LINES) events.delete(events.keys().next().value);
  renderDevices($('.devices', r.card), r.devices || {}, events);
}

// ---------------------------------------------------------------------------------------------
// The 3D view (viser has its own server; the iframe points at it).
let vizLoaded = false;
async function loadViz() {
  if (vizLoaded) return;
  try {
    const { data } = await api.get('/api/viz');
    const u = new URL(data.url, location.href);
    // A server bound to all interfaces reports 0.0.0.0; the tablet reaches it by our host name.
    if (['0.0.0.0', '::', ''].includes(u.hostname)) u.hostname = location.hostname;
    $('#viz-frame').src = u.toString();
    $('#viz-status').textContent = `3D view from ${u.host}. Drag to orbit, scroll to zoom. It only shows; edit in the Live map tab.`;
    vizLoaded = true;
  } catch (err) {
    $('#viz-status').textContent = `The 3D view is not available: ${err.message}. ${err.advice || ''}`;
  }
}

// ---------------------------------------------------------------------------------------------
// Map history: versions, diff against the active one, roll back.
async function loadHistory() {
  try {
    const { data } = await api.get('/api/map/versions');
    const tbody = $('#versions tbody');
    const rows = (Array.isArray(data) ? data : data?.versions || []).slice().sort((a, b) => b.version - a.version);
    tbody.replaceChildren(...rows.map((v) => {
      const tr = document.createElement('tr');
      tr.dataset.version = String(v.version);
      if (v.active) tr.classList.add('active');
      for (const text of [String(v.version), formatWhen(v.created_at), v.author || '', v.message || '', v.active ? 'active' : '']) {
        tr.appendChild(Object.assign(document.createElement('td'), { textContent: text }));
      }
      tr.addEventListener('click', () => showDiff(v, rows.find((x) => x.active)));
      return tr;
    }));
  } catch (err) { showError(err, 'Could not load the map history'); }
}

function formatWhen(t) {
  if (t == null || t === '') return '';
  const d = typeof t === 'number' ? new Date(t < 1e12 ? t * 1000 : t) : new Date(String(t).replace(' ', 'T'));
  return Number.isNaN(d.getTime()) ? String(t) : d.toLocaleString();
}

async function showDiff(v, active) {
  state.historySelected = v;
  for (const tr of document.querySelectorAll('#versions tbody tr')) tr.classList.toggle('selected', tr.dataset.version === String(v.version));
  const box = $('#diff');
  box.replaceChildren();
  $('#activate').hidden = !canEdit() || v.active;
  if (v.active || !active) { $('#diff-title').textContent = `Version ${v.version} is the active map.`; $('.preview-wrap').hidden = true; return; }
  $('#diff-title').textContent = `Going from the active version ${active.version} back to version ${v.version} would:`;
  try {
    const [{ data }, { data: old }] = await Promise.all([
      api.get(`/api/map/diff?from=${encodeURIComponent(active.version)}&to=${encodeURIComponent(v.version)}`),
      api.get(`/api/map/versions/${encodeURIComponent(v.version)}`),
    ]);
    showPreview(old, data);
    const lines = diffLines(data);
    const ul = document.createElement('ul');
    ul.className = 'diff-list';
    ul.replaceChildren(...(lines.length ? lines : ['change nothing']).map((l) => Object.assign(document.createElement('li'), { textContent: l })));
    box.appendChild(ul);
  } catch (err) { box.textContent = `No diff: ${err.message}`; }
}

// GET /api/map/diff answers {tables|tags: {added, removed, changed: [{number|uid, fields: {f: {from, to}}}]},
// pantry: {from, to} | null, walls: {from, to} | null}; this turns it into sentences.
let previewView = null;
function showPreview(map, diff) {
  const wrap = $('.preview-wrap');
  wrap.hidden = false;
  $('#preview-version').textContent = String(map.version);
  if (!previewView) previewView = new MapView($('#preview-map'));
  previewView.userMovedView = false;
  previewView.setMap(map);
  const t = diff?.tables || {}, g = diff?.tags || {};
  const nums = [...(t.added || []), ...(t.removed || []), ...(t.changed || [])].map((x) => x.number);
  const uids = [...(g.added || []), ...(g.removed || []), ...(g.changed || [])].map((x) => x.uid);
  previewView.highlight(nums, uids);
}

const DIFF_FIELD_WORDS = { x: 'x', y: 'y', radius: 'radius', sign_yaw: 'sign direction', sign_height: 'sign height',
  sign_diameter: 'sign diameter', sign_colour: 'map colour', number: 'number', uid: 'UID' };
export function diffLines(d) {
  const out = [];
  // With units and plain words: "x 6.45 → 6.75" said neither metres nor which way.
  const METRES = new Set(['x', 'y', 'radius', 'sign_height', 'sign_diameter', 'width', 'depth']);
  const show = (f, v) => (v == null ? 'none' : f === 'sign_yaw' || f === 'yaw' ? `${Math.round(Number(v) * DEG)}°`
    : METRES.has(f) && Number.isFinite(Number(v)) ? `${Number(v).toFixed(2)} m` : fmt(v));
  const name = (f) => DIFF_FIELD_WORDS[f] || f.replaceAll('_', ' ');
  for (const [kind, key, id] of [['table', 'tables', 'number'], ['tag', 'tags', 'uid']]) {
    const part = d?.[key] || {};
    const added = part.added || [], removed = part.removed || [];
    if (kind === 'tag' && added.length + removed.length > 6) {
      if (added.length) out.push(`add ${added.length} tags`);
      if (removed.length) out.push(`remove ${removed.length} tags`);
    } else {
      for (const x of added) out.push(`add ${kind} ${x?.[id] ?? x}${x?.x != null ? ` at (${fmt(x.x)}, ${fmt(x.y)}) m` : ''}`);
      for (const x of removed) out.push(`remove ${kind} ${x?.[id] ?? x}`);
    }
    for (const x of part.changed || []) {
      const fields = x.fields || {};
      const what = Object.entries(fields).map(([f, c]) => `${name(f)} ${show(f, c?.from)} → ${show(f, c?.to)}`).join(', ');
      out.push(`change ${kind} ${x[id]}${what ? ` (${what})` : ''}`);
    }
  }
  if (d?.pantry) out.push(`move the pantry${d.pantry.to ? ` to (${fmt(d.pantry.to.x)}, ${fmt(d.pantry.to.y)}) m` : ''}`);
  if (d?.walls) out.push(`change the walls (${d.walls.from} → ${d.walls.to} segments)`);
  if (d?.name) out.push(`rename the map to "${d.name.to}"`);
  if (d?.sign_diameter) out.push(`sign diameter ${Number(d.sign_diameter.from).toFixed(2)} m → ${Number(d.sign_diameter.to).toFixed(2)} m`);
  return out;
}

$('#activate').addEventListener('click', async () => {
  const v = state.historySelected;
  if (!v) return;
  if (state.editing && state.draft?.dirty) { showBanner('error', 'You have unsaved map changes.', 'Save or discard them in the Live map tab first.'); return; }
  try {
    await api.post(`/api/map/versions/${encodeURIComponent(v.version)}/activate`, {}, { ifMatch: state.map?.version });
    await loadMap();
    showBanner('ok', `Version ${v.version} is active again (as new version ${state.map.version}).`, 'The robots use it from now on.');
    await loadHistory();
    $('#diff').replaceChildren();
    $('#diff-title').textContent = 'Pick a version to see what changed';
    $('#activate').hidden = true;
  } catch (err) { showError(err, 'Roll back failed'); }
});

// ---------------------------------------------------------------------------------------------
// Why the service is degraded, where the staff look: top of the side panel. The service may say
// "degraded" with no problems listed (a device not connected, say): then the devices the robot
// cards know of that are not well are the reason shown (the badge's tooltip was empty).
function renderHealth() {
  const data = state.health;
  if (!data) return;
  let problems = Array.isArray(data.problems) ? data.problems.map(String) : [];
  if (data.status !== 'ok' && problems.length === 0) {
    for (const r of state.robots.values()) {
      const devs = r.devices?.devices ?? r.devices;
      if (!devs || typeof devs !== 'object' || Array.isArray(devs)) continue;
      for (const [name, d] of Object.entries(devs)) {
        if (d && typeof d === 'object' && !describeDevice(name, d).ok) {
          problems.push(`${r.name}: ${String(name).replaceAll('_', ' ')} ${d.connected === false ? 'not connected' : 'not reporting'}`);
        }
      }
    }
    if (problems.length === 0) problems = ['The service reports a problem without naming it; the robot cards below list each device.'];
  }
  const box = $('#health-problems');
  box.hidden = data.status === 'ok' && problems.length === 0;
  $('ul', box).replaceChildren(...problems.map((p) => Object.assign(document.createElement('li'), { textContent: p })));
  $('#connection').title = problems.join('\n');
}

async function health() {
  try {
    const { data } = await api.get('/api/health');
    clearBanner('network');
    state.health = data;
    renderHealth();
    if (state.ws?.readyState !== 1) setConnection(data.status === 'ok' ? 'polling' : 'degraded', data.status === 'ok' ? 'Connected' : 'Degraded');
    else if (data.status !== 'ok') setConnection('degraded', 'Live · degraded');
    else setConnection('live', 'Live');
  } catch { setConnection('down', 'Service unreachable'); }
}

async function main() {
  await refreshMe();
  await loadMap();
  await loadRobots();
  connectWs();
  health();
  setInterval(loadRobots, 3000);
  setInterval(refreshImages, 1000);
  setInterval(refreshDiagnostics, 2000);
  setInterval(health, 5000);
  // Staleness is time-based: re-describe robots even when no message arrives.
  setInterval(() => { for (const id of state.robots.keys()) refreshRobot(id); }, 1000);
  refreshImages();
  refreshDiagnostics();
  document.body.dataset.ready = '1';
}

// A draft lives only in this page: reloading or closing the tab would drop it without a word.
// The browser asks "Leave site?" while the draft (or one kept over a viewer's login) differs from
// the saved map.
export function hasUnsavedDraft() {
  const d = state.draft || state.keptDraft;
  return !!d && JSON.stringify(d.map) !== JSON.stringify(d.base);
}
window.addEventListener('beforeunload', (e) => {
  if (!hasUnsavedDraft()) return;
  e.preventDefault();
  e.returnValue = '';   // older Chromium needs it set to show the prompt
});

window.tableside = { state, mapView, hasUnsavedDraft }; // for the browser tests and for debugging in the console
main();
