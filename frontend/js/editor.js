// Map editing as a draft: changes stay in the page (with undo/redo) until "Save as new version",
// which validates with POST /api/map/validate and then PUTs the whole map with If-Match, so the
// service activates a version only after it has been checked and nobody else's edit is lost.
import { api } from './api.js';
import { wrapAngle } from './geometry.js';

const clone = (o) => JSON.parse(JSON.stringify(o));
const round = (v, d = 3) => Math.round(v * 10 ** d) / 10 ** d;

export class MapDraft {
  constructor(serverMap) {
    this.reset(serverMap);
  }

  reset(serverMap) {
    this.base = clone(serverMap);
    this.version = serverMap.version;
    this.map = clone(serverMap);
    this.undoStack = [];
    this.redoStack = [];
  }

  get dirty() { return this.undoStack.length > 0; }

  // Every change goes through here so that it can be undone.
  change(fn, what) {
    const before = JSON.stringify(this.map);
    fn(this.map);
    if (JSON.stringify(this.map) === before) return false;
    this.undoStack.push({ state: before, what });
    this.redoStack = [];
    return true;
  }

  // A drag makes many small moves; record one undo step at its start. A press that moves nothing
  // (a click to select) is dropped again and gives the redo steps back: only a change clears them.
  checkpoint(what) { this.undoStack.push({ state: JSON.stringify(this.map), what, redo: this.redoStack }); this.redoStack = []; }
  dropCheckpointIfUnchanged() {
    const top = this.undoStack[this.undoStack.length - 1];
    if (!top || !('redo' in top)) return;
    if (top.state === JSON.stringify(this.map)) { this.undoStack.pop(); this.redoStack = top.redo; }
    else delete top.redo;
  }

  undo() {
    const step = this.undoStack.pop();
    if (!step) return null;
    this.redoStack.push({ state: JSON.stringify(this.map), what: step.what });
    this.map = JSON.parse(step.state);
    return step.what;
  }

  redo() {
    const step = this.redoStack.pop();
    if (!step) return null;
    this.undoStack.push({ state: JSON.stringify(this.map), what: step.what });
    this.map = JSON.parse(step.state);
    return step.what;
  }

  table(n) { return (this.map.tables || []).find((t) => t.number === n); }
  tag(uid) { return (this.map.tags || []).find((t) => t.uid === uid); }

  nextTableNumber() {
    const used = new Set((this.map.tables || []).map((t) => t.number));
    let n = 1;
    while (used.has(n)) n++;
    return n;
  }

  nextTagUid() {
    // Suggest a uid above the largest hex uid in use; the staff overwrite it with the real tag's uid.
    let max = 0n;
    let width = 8;
    for (const t of this.map.tags || []) {
      if (/^[0-9a-fA-F]+$/.test(t.uid)) { const v = BigInt('0x' + t.uid); if (v > max) max = v; width = Math.max(width, t.uid.length); }
    }
    return (max + 1n).toString(16).toUpperCase().padStart(width, '0');
  }

  addTable(x, y) {
    const tables = this.map.tables || (this.map.tables = []);
    const like = tables[tables.length - 1] || {};
    const t = {
      number: this.nextTableNumber(), x: round(x), y: round(y), radius: like.radius ?? 0.45,
      sign_height: like.sign_height ?? 1.2, sign_yaw: 0,
    };
    this.change((m) => m.tables.push(t), `add table ${t.number}`);
    return t;
  }

  moveTable(n, x, y) { const t = this.table(n); if (t) { t.x = round(x); t.y = round(y); } }
  turnTable(n, yaw) { const t = this.table(n); if (t) t.sign_yaw = round(wrapAngle(yaw), 4); }

  updateTable(n, fields) {
    const t = this.table(n);
    if (!t) return false;
    return this.change(() => {
      for (const [k, v] of Object.entries(fields)) {
        if (v === '' || v == null) delete t[k];
        else t[k] = v;
      }
    }, `change table ${n}`);
  }

  deleteTable(n) { return this.change((m) => { m.tables = m.tables.filter((t) => t.number !== n); }, `delete table ${n}`); }

  addTag(x, y, uid) {
    const tag = { uid: uid || this.nextTagUid(), x: round(x), y: round(y) };
    this.change((m) => (m.tags || (m.tags = [])).push(tag), `add tag ${tag.uid}`);
    return tag;
  }
  moveTag(uid, x, y) { const t = this.tag(uid); if (t) { t.x = round(x); t.y = round(y); } }
  updateTag(uid, fields) { const t = this.tag(uid); return t ? this.change(() => Object.assign(t, fields), `change tag ${uid}`) : false; }
  deleteTag(uid) { return this.change((m) => { m.tags = m.tags.filter((t) => t.uid !== uid); }, `delete tag ${uid}`); }

  updatePantry(fields) {
    return this.change((m) => { m.pantry = { ...(m.pantry || {}), ...fields }; }, 'change pantry');
  }

  // The body for validate/PUT: the map file format (+ walls); the version travels in If-Match.
  body() {
    const m = clone(this.map);
    delete m.version;
    return m;
  }

  async validate() {
    const { data } = await api.post('/api/map/validate', this.body());
    return { ok: !!data?.ok, problems: Array.isArray(data?.problems) ? data.problems : [] };
  }

  async save(message) {
    const body = { ...this.body(), message: (message || 'edited in the dashboard').slice(0, 500) };
    const { data, etag } = await api.put('/api/map', body, { ifMatch: this.version });
    return { map: data, version: etag ?? data?.version };
  }

  // After a 409 (or a newer version announced): carry this draft's changes over onto the newer
  // server map, field by field against the version the draft started from, so their changes stay:
  // only the fields I changed are carried over; a table I added whose number they took meanwhile
  // is renumbered; what we both changed differently is listed. Returns
  // {conflicts: [sentences], notes: [sentences]} (a tester's rebase kept his whole copy of every
  // table both touched, deleting the other editor's new table and undoing their edits).
  rebase(newServerMap) {
    const theirs = clone(newServerMap);
    const conflicts = [], notes = [];
    const same = (a, b) => JSON.stringify(a) === JSON.stringify(b);
    const show = (f, v) => (v === undefined ? 'none' : f === 'sign_yaw' || f === 'yaw' ? `${Math.round(v * 180 / Math.PI)}°`
      : typeof v === 'number' ? `${round(v, 3)}${['x', 'y', 'radius', 'sign_height', 'sign_diameter', 'width', 'depth'].includes(f) ? ' m' : ''}` : String(v));
    // My changed fields of one object, onto theirs; a field both changed differently keeps mine and is named.
    const mergeFields = (label, b, m, t) => {
      const out = { ...t };
      for (const f of new Set([...Object.keys(b), ...Object.keys(m)])) {
        if (same(b[f], m[f])) continue;
        if (!same(t[f], b[f]) && !same(t[f], m[f])) {
          conflicts.push(`${label} ${f.replaceAll('_', ' ')}: yours ${show(f, m[f])}, theirs ${show(f, t[f])} (yours is kept; type theirs back if it is right)`);
        }
        if (m[f] === undefined) delete out[f]; else out[f] = m[f];
      }
      return out;
    };
    const merge = (key, id, label) => {
      const base = new Map((this.base[key] || []).map((x) => [x[id], x]));
      const mine = new Map((this.map[key] || []).map((x) => [x[id], x]));
      const next = new Map((theirs[key] || []).map((x) => [x[id], x]));
      const added = [];
      for (const k of new Set([...base.keys(), ...mine.keys()])) {
        const b = base.get(k), m = mine.get(k), t = next.get(k);
        if (same(b, m)) continue;
        if (b === undefined) { added.push(m); continue; }          // I added it
        if (m === undefined) {                                      // I deleted it
          if (t === undefined || same(t, b)) next.delete(k);
          else conflicts.push(`${label} ${k}: you removed it, they changed it (it is kept; remove it again if it should go)`);
          continue;
        }
        if (t === undefined) {                                      // I changed it, they deleted it
          conflicts.push(`${label} ${k}: they removed it, you changed it (it stays removed; add it again if it is still there)`);
          continue;
        }
        next.set(k, mergeFields(`${label} ${k}`, b, m, t));
      }
      for (const m of added) {
        const t = next.get(m[id]);
        if (t === undefined) { next.set(m[id], m); continue; }
        if (same(t, m)) continue;                                   // we both added the same thing
        if (key === 'tables') {
          // Both added a table with this number: theirs keeps it, mine gets the next free one.
          const used = new Set([...next.keys(), ...mine.keys()]);
          let n = 1;
          while (used.has(n)) n++;
          notes.push(`Your new table ${m.number} is now table ${n}: they added a table ${m.number} too.`);
          next.set(n, { ...m, number: n });
        } else {
          // One physical tag has one place: both placed it; mine is kept and named.
          next.set(m[id], m);
          conflicts.push(`${label} ${m[id]}: you both added it, at different places (yours is kept; theirs was at (${round(t.x, 2)}, ${round(t.y, 2)}) m)`);
        }
      }
      theirs[key] = [...next.values()];
    };
    merge('tables', 'number', 'table');
    merge('tags', 'uid', 'tag');
    const bp = this.base.pantry, mp = this.map.pantry, tp = theirs.pantry;
    if (!same(bp, mp)) {
      if (bp && mp && tp) theirs.pantry = mergeFields('pantry', bp, mp, tp);
      else {
        if (!same(tp, bp)) conflicts.push('pantry: you both changed it (yours is kept)');
        theirs.pantry = clone(mp);
      }
    }
    // Anything else the draft changed (the editor does not change walls or the name, but be safe).
    for (const k of Object.keys({ ...this.base, ...this.map })) {
      if (['tables', 'tags', 'pantry', 'version'].includes(k) || same(this.base[k], this.map[k])) continue;
      if (!same(theirs[k], this.base[k]) && !same(theirs[k], this.map[k])) conflicts.push(`${k.replaceAll('_', ' ')}: you both changed it (yours is kept)`);
      theirs[k] = clone(this.map[k]);
    }
    const undo = JSON.stringify(this.map);
    this.base = clone(newServerMap);
    this.version = newServerMap.version;
    this.map = theirs;
    this.undoStack = [{ state: undo, what: 'carry changes over to the newer map' }];
    this.redoStack = [];
    return { conflicts, notes };
  }

  // A short list of what the draft changes against the version it started from.
  summary() {
    const out = [];
    const key = (t) => JSON.stringify(t);
    const before = new Map((this.base.tables || []).map((t) => [t.number, t]));
    const after = new Map((this.map.tables || []).map((t) => [t.number, t]));
    for (const [n, t] of after) {
      if (!before.has(n)) out.push(`table ${n} added`);
      else if (key(before.get(n)) !== key(t)) out.push(`table ${n} changed`);
    }
    for (const n of before.keys()) if (!after.has(n)) out.push(`table ${n} removed`);
    const tb = new Map((this.base.tags || []).map((t) => [t.uid.toUpperCase(), t]));
    const ta = new Map((this.map.tags || []).map((t) => [t.uid.toUpperCase(), t]));
    const added = [...ta.keys()].filter((u) => !tb.has(u));
    const removed = [...tb.keys()].filter((u) => !ta.has(u));
    const moved = [...ta.keys()].filter((u) => tb.has(u) && key(tb.get(u)) !== key(ta.get(u)));
    const few = (verb, uids) => (uids.length === 1 ? `tag ${uids[0]} ${verb}` : `${uids.length} tags ${verb}`);
    if (added.length) out.push(few('added', added));
    if (removed.length) out.push(few('removed', removed));
    if (moved.length) out.push(few('moved', moved));
    if (key(this.base.pantry) !== key(this.map.pantry)) out.push('pantry changed');
    return out;
  }
}
