// The REST client: every error becomes an ApiError whose `.advice` tells a person what to do.

export class ApiError extends Error {
  constructor(status, detail, body) {
    super(typeof detail === 'string' ? detail : JSON.stringify(detail));
    this.status = status;
    this.body = body || {};
    this.problems = Array.isArray(body?.problems) ? body.problems
      : Array.isArray(body?.detail?.problems) ? body.detail.problems
      : Array.isArray(body?.detail) ? body.detail.map((d) => ({ kind: 'invalid', message: `${(d.loc || []).join('.')}: ${d.msg}` }))
      : [];
    this.advice = adviceFor(status, this.message, this.body);
  }
}

function detailText(body) {
  const d = body?.detail;
  if (typeof d === 'string') return d;
  if (d && typeof d === 'object' && !Array.isArray(d) && d.message) return d.message;
  if (Array.isArray(d)) return d.map((x) => x.msg || JSON.stringify(x)).join('; ');
  return body?.message || '';
}

export function adviceFor(status, message, body) {
  switch (status) {
    case 401: return 'Log in (top right) with your name and token, then try again.';
    case 403: return 'Your account may only look at the map. Ask a manager for an editor account to change it.';
    case 404: return 'It is no longer there; someone may have deleted it. The page has the latest map now.';
    case 409: {
      const mine = body?.your_version ?? body?.if_match ?? body?.expected ?? body?.detail?.your_version;
      const cur = body?.current_version ?? body?.current ?? body?.detail?.current_version;
      const which = mine != null && cur != null ? ` (you edited version ${mine}; it is now version ${cur})` : '';
      return `Someone else changed the map while you were editing${which}. Nothing of yours was saved. Reload the map and make your change again.`;
    }
    case 412: return 'The map changed since you loaded it. Reload the map and make your change again.';
    case 422: return 'The map was not changed. Fix the problems listed, then save again.';
    case 428: return 'The page did not say which map version it changes. Reload the map and try again.';
    case 429: return 'Too many attempts. Wait a minute and try again.';
    case 503: return 'Not available yet. Wait a few seconds.';
    default: return status >= 500 ? 'The service had a problem. Try again; if it persists tell the manager.' : '';
  }
}

export async function request(method, path, { body, ifMatch, headers = {} } = {}) {
  const h = { Accept: 'application/json', ...headers };
  if (body !== undefined) h['Content-Type'] = 'application/json';
  if (ifMatch != null) h['If-Match'] = `"${ifMatch}"`;
  let res;
  try {
    res = await fetch(path, { method, headers: h, body: body === undefined ? undefined : JSON.stringify(body), credentials: 'same-origin' });
  } catch (e) {
    throw new ApiError(0, 'Cannot reach the Tableside service', { advice: 'Check the network connection.' });
  }
  const text = await res.text();
  let data = null;
  if (text) { try { data = JSON.parse(text); } catch { data = text; } }
  if (!res.ok) {
    const b = data && typeof data === 'object' ? data : { detail: String(data || res.statusText) };
    throw new ApiError(res.status, detailText(b) || `${res.status} ${res.statusText}`, b);
  }
  return { data, etag: parseEtag(res.headers.get('ETag')), status: res.status };
}

export function parseEtag(v) {
  if (!v) return null;
  const m = /^(?:W\/)?"?([^"]*)"?$/.exec(v.trim());
  if (!m) return null;
  const n = Number(m[1]);
  return Number.isFinite(n) && m[1] !== '' ? n : m[1];
}

export const api = {
  get: (p) => request('GET', p),
  post: (p, body, opts) => request('POST', p, { body, ...opts }),
  put: (p, body, opts) => request('PUT', p, { body, ...opts }),
  patch: (p, body, opts) => request('PATCH', p, { body, ...opts }),
  del: (p, opts) => request('DELETE', p, opts),
};
