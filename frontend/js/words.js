// What a robot's state means, in words a waiter understands. Pure functions (tested in the browser).
import { covEllipse } from './geometry.js';

// Levels drive the colour of the marker and the badge: good (green), fair (teal), warn (amber),
// lost (red), stale (grey), unknown (grey).
export const LEVEL_COLOURS = {
  good: '#0a7d32', fair: '#00677f', warn: '#b25e00', lost: '#c4001a', stale: '#5b5b5b', unknown: '#5b5b5b',
};

// Plus-minus in the unit a person reads easily: mm under 1 cm, cm under 1 m, m above.
export function formatPlusMinus(metres) {
  if (!Number.isFinite(metres)) return '±?';
  if (metres < 0.01) return `±${Math.max(1, Math.round(metres * 1000))} mm`;
  if (metres < 1) return `±${Math.round(metres * 100)} cm`;
  return `±${metres.toFixed(1)} m`;
}

// The 95 % error bound of a pose: the major semi-axis of its covariance ellipse.
export function errorBound(pose) {
  const e = covEllipse(pose?.cov);
  return e ? e.rx : Infinity;
}

const MODE_WORDS = [
  // [pattern on the engine's mode name, level, headline, what to do]
  [/lost|search|init|global|unlocali|none|unknown/, 'lost', 'Searching for table signs',
    'It does not know where it is yet. It needs to see two or three table signs; keep the aisle in front of it clear.'],
  [/pantry|rfid|tag|precise/, 'good', 'Exactly placed by the floor tags', 'Precise enough to dock at the pantry.'],
  [/odom|dead|reckon|coast|wheel/, 'warn', 'Going by its wheels only',
    'No table sign seen for a while; the position drifts slowly until it sees one again.'],
  // DEGRADED (README): the wheels are silent, so the covariance grows as fast as the robot could move.
  [/degrad/, 'warn', 'No wheel readings: position uncertain and growing',
    'Its wheels stopped reporting, so it cannot tell how far it moves; the uncertainty grows until they report again or it reads table signs. Check the wheels in the device list below.'],
  [/fault|error/, 'warn', 'Working, but a device has a problem', 'See the device list below.'],
];

export function describeState(pose, { ageSec = 0, staleAfterSec = 5, mode = null } = {}) {
  if (!pose) {
    const m = String(mode || '').toLowerCase();
    if (/offline/.test(m)) return { level: 'stale', headline: 'Offline', detail: 'The service has no connection to this robot. Check that it is switched on.' };
    if (/start/.test(m)) return { level: 'unknown', headline: 'Starting up', detail: 'Its devices are starting; it looks for table signs next.' };
    if (MODE_WORDS[0][0].test(m) && m) {
      return { level: 'lost', headline: 'Searching for table signs',
        detail: 'It has not found its position yet. It needs to see two or three table signs, or an editor can set its position by hand.' };
    }
    return { level: 'unknown', headline: 'Not located yet', detail: 'Waiting for its first table sign or floor tag.' };
  }
  const err = errorBound(pose);
  const pm = formatPlusMinus(err);
  if (ageSec > staleAfterSec) {
    return { level: 'stale', headline: `No news for ${Math.round(ageSec)} s`,
      detail: 'The robot stopped reporting. Check that it is switched on and within Wi-Fi range.' };
  }
  const poseMode = String(pose.mode || mode || '').toLowerCase();
  for (const [pattern, level, headline, detail] of MODE_WORDS) {
    if (!pattern.test(poseMode)) continue;
    if (level === 'lost') return { level, headline, detail };
    // The colour follows the legend, and the headline agrees with the colour: red is "lost".
    if (err > 0.5) {
      return { level: 'lost', headline: `Lost: ${headline[0].toLowerCase()}${headline.slice(1)} (${pm})`,
        detail: `${detail} Its position is too uncertain to serve until then.` };
    }
    return { level, headline: `${headline} (${pm})`, detail };
  }
  if (err <= 0.05) return { level: 'good', headline: `Knows where it is (${pm})`, detail: 'Reading table signs as it drives.' };
  if (err <= 0.2) return { level: 'fair', headline: `Knows roughly where it is (${pm})`, detail: 'Good enough to drive; it sharpens at the next sign.' };
  if (err <= 0.5) return { level: 'warn', headline: `Not sure where it is (${pm})`, detail: 'It drives carefully until it reads a sign.' };
  return { level: 'lost', headline: `Lost (${pm})`, detail: 'Its position is too uncertain to serve. Drive it near a few tables or set its pose.' };
}

// Device health in words: a device is fine when connected and recently heard from.
export function describeDevice(name, d, nowSec = Date.now() / 1000) {
  if (!d || typeof d !== 'object') return { ok: false, text: `${name}: no report` };
  const connected = d.connected !== false && d.status !== 'error' && d.status !== 'disconnected';
  const parts = [];
  if (d.frames != null) parts.push(`${d.frames} frames`);
  if (d.errors) parts.push(`${d.errors} errors`);
  if (d.last_seen != null && Number.isFinite(Number(d.last_seen)) && Number(d.last_seen) > 1e9) {
    const age = Math.max(0, nowSec - Number(d.last_seen));
    parts.push(age < 2 ? 'live' : `last heard ${Math.round(age)} s ago`);
  }
  const recent = d.last_seen != null && nowSec - Number(d.last_seen) < 5;
  if (d.last_error && d.errors) parts.push(`last problem: ${d.last_error}`);
  if (d.warning) parts.push(String(d.warning));
  if (d.message) parts.push(String(d.message));
  if (d.error) parts.push(String(d.error));
  const label = String(name).replaceAll('_', ' ');
  return { ok: connected && (d.last_seen == null || recent), text: `${label}: ${connected ? 'connected' : 'NOT CONNECTED'}${parts.length ? ' · ' + parts.join(' · ') : ''}` };
}
