// Pure geometry for the map view: no DOM, so the browser tests can call it directly.
// Everything is in the map frame (REP 103: x east/right, y north/up, metres, radians).

// Chi-square quantile for 2 degrees of freedom at 95 %: -2 ln(1 - 0.95).
export const CHI2_95_2DOF = -2 * Math.log(1 - 0.95);

export function wrapAngle(a) {
  // To (-pi, pi], as backend/localization/frames.py does.
  let w = ((a + Math.PI) % (2 * Math.PI) + 2 * Math.PI) % (2 * Math.PI) - Math.PI;
  if (w <= -Math.PI) w += 2 * Math.PI;
  return w;
}

// The 95 % confidence ellipse of the (x, y) block of a row-major 3x3 covariance.
// Returns semi-axes in metres (rx >= ry) and the map-frame angle of the rx axis.
export function covEllipse(cov, quantile = CHI2_95_2DOF) {
  if (!Array.isArray(cov) || cov.length < 5) return null;
  const a = Number(cov[0]), b = 0.5 * (Number(cov[1]) + Number(cov[3])), c = Number(cov[4]);
  if (![a, b, c].every(Number.isFinite)) return null;
  // Eigenvalues of the symmetric 2x2 [[a, b], [b, c]].
  const mean = 0.5 * (a + c);
  const radius = Math.hypot(0.5 * (a - c), b);
  const l1 = Math.max(mean + radius, 0), l2 = Math.max(mean - radius, 0);
  const angle = 0.5 * Math.atan2(2 * b, a - c);
  return { rx: Math.sqrt(quantile * l1), ry: Math.sqrt(quantile * l2), angle };
}

// A view maps world metres to screen pixels with y flipped:
//   sx = tx + scale * x,  sy = ty - scale * y
export function worldToScreen(view, x, y) {
  return [view.tx + view.scale * x, view.ty - view.scale * y];
}

export function screenToWorld(view, sx, sy) {
  return [(sx - view.tx) / view.scale, (view.ty - sy) / view.scale];
}

// Zoom by `factor` keeping the world point under screen point (sx, sy) fixed.
export function zoomAt(view, factor, sx, sy, minScale = 2, maxScale = 2000) {
  const scale = Math.min(maxScale, Math.max(minScale, view.scale * factor));
  const [wx, wy] = screenToWorld(view, sx, sy);
  return { scale, tx: sx - scale * wx, ty: sy + scale * wy };
}

export function pantryCorners(p) {
  if (!p) return [];
  const c = Math.cos(p.yaw || 0), s = Math.sin(p.yaw || 0);
  const hw = (p.width || 0) / 2, hd = (p.depth || 0) / 2;
  // yaw is the outward normal of the service face: depth runs along it, width along the face.
  return [[-hd, -hw], [hd, -hw], [hd, hw], [-hd, hw]].map(([u, v]) => [p.x + c * u - s * v, p.y + s * u + c * v]);
}

// The floor in front of the pantry's service face where its tag grid goes (axis-aligned bounds):
// from `near` to `far` metres out from the face, the face's width across.
export function pantryApproach(p, near = 0.15, far = 0.8) {
  if (!p) return null;
  const c = Math.cos(p.yaw || 0), s = Math.sin(p.yaw || 0);
  const hw = (p.width || 0) / 2, d0 = (p.depth || 0) / 2 + near, d1 = (p.depth || 0) / 2 + far;
  const pts = [[d0, -hw], [d1, -hw], [d1, hw], [d0, hw]].map(([u, v]) => [p.x + c * u - s * v, p.y + s * u + c * v]);
  const xs = pts.map((q) => q[0]), ys = pts.map((q) => q[1]);
  return { x0: Math.min(...xs), y0: Math.min(...ys), x1: Math.max(...xs), y1: Math.max(...ys) };
}

// Walls arrive as polylines; accept the shapes a map file may reasonably use:
// [[x,y],[x,y],...] (one polyline), [[[x,y],...], ...] (several), or
// [{"x0","y0","x1","y1"}] / [{"points": [[x,y],...]}] / [{"start":[x,y],"end":[x,y]}].
export function parseWalls(walls) {
  if (!Array.isArray(walls) || walls.length === 0) return [];
  const isPoint = (p) => Array.isArray(p) && p.length >= 2 && typeof p[0] === 'number' && typeof p[1] === 'number';
  const isSegment = (w) => Array.isArray(w) && w.length === 4 && w.every((v) => typeof v === 'number');
  if (walls.every(isSegment)) return walls.map((w) => [[w[0], w[1]], [w[2], w[3]]]);
  if (walls.every(isPoint)) return [walls.map((p) => [p[0], p[1]])];
  const out = [];
  for (const w of walls) {
    if (Array.isArray(w)) {
      if (w.every(isPoint)) out.push(w.map((p) => [p[0], p[1]]));
      else if (w.length === 4 && w.every((v) => typeof v === 'number')) out.push([[w[0], w[1]], [w[2], w[3]]]);
    } else if (w && typeof w === 'object') {
      if (Array.isArray(w.points) && w.points.every(isPoint)) out.push(w.points.map((p) => [p[0], p[1]]));
      else if (['x0', 'y0', 'x1', 'y1'].every((k) => typeof w[k] === 'number')) out.push([[w.x0, w.y0], [w.x1, w.y1]]);
      else if (isPoint(w.start) && isPoint(w.end)) out.push([w.start, w.end]);
      else if (isPoint(w.a) && isPoint(w.b)) out.push([w.a, w.b]);
    }
  }
  return out;
}

// What the view fits: the room (its walls), not every item, so one tag typed at (1000, -50) does
// not shrink the restaurant to a dot and dragging a table past a wall does not re-fit the view.
// A map without walls fits its items.
export function mapBounds(map) {
  const xs = [], ys = [];
  const add = (x, y) => { if (Number.isFinite(x) && Number.isFinite(y)) { xs.push(x); ys.push(y); } };
  for (const line of parseWalls(map?.walls)) for (const [x, y] of line) add(x, y);
  if (xs.length) return { minX: Math.min(...xs), minY: Math.min(...ys), maxX: Math.max(...xs), maxY: Math.max(...ys) };
  for (const t of map?.tables || []) { const r = t.radius || 0.4; add(t.x - r, t.y - r); add(t.x + r, t.y + r); }
  for (const g of map?.tags || []) add(g.x, g.y);
  for (const [x, y] of pantryCorners(map?.pantry)) add(x, y);
  if (xs.length === 0) return { minX: -5, minY: -5, maxX: 5, maxY: 5 };
  return { minX: Math.min(...xs), minY: Math.min(...ys), maxX: Math.max(...xs), maxY: Math.max(...ys) };
}

// `topPx` keeps room above the map for buttons floating over it.
export function fitView(bounds, width, height, marginPx = 24, topPx = marginPx, bottomPx = marginPx) {
  const w = Math.max(bounds.maxX - bounds.minX, 0.5), h = Math.max(bounds.maxY - bounds.minY, 0.5);
  const usableH = Math.max(1, height - topPx - bottomPx);
  const scale = Math.max(1e-3, Math.min((width - 2 * marginPx) / w, usableH / h));
  const cx = (bounds.minX + bounds.maxX) / 2, cy = (bounds.minY + bounds.maxY) / 2;
  return { scale, tx: width / 2 - scale * cx, ty: topPx + usableH / 2 + scale * cy };
}

// Axis-aligned tag grid points inside a rectangle, spacing in metres (mirrors POST /api/tags/grid
// so the editor can preview what the server will add).
export function gridPoints(x0, y0, x1, y1, spacing) {
  if (!(spacing > 0)) return [];
  const [ax, bx] = [Math.min(x0, x1), Math.max(x0, x1)], [ay, by] = [Math.min(y0, y1), Math.max(y0, y1)];
  const nx = Math.floor((bx - ax) / spacing + 1e-9) + 1, ny = Math.floor((by - ay) / spacing + 1e-9) + 1;
  if (nx * ny > 5000) return [];
  const pts = [];
  for (let j = 0; j < ny; j++) for (let i = 0; i < nx; i++) pts.push([ax + i * spacing, ay + j * spacing]);
  return pts;
}
