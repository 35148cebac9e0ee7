"""The printable table-number sign (the paper's artificial landmark, §2.4 and §4.2) and its print sheet.

Design (what is printed is what is read: the reader's templates come from `render_sign`):

* An RGBA square; the sign's outer circle touches the image edges; transparent outside it.
* Outer ring, radius 1.0 → `RING_INNER_RATIO` (0.76) of the sign radius, in a saturated blue-violet,
  RGB (170, 0, 255), hue 280° (OpenCV hue 140). Why this colour: a restaurant is full of wood and
  leather (orange-brown, hue 20–40°), skin (hue 0–30°), red food, sauces, wine and table cloths (hue
  330–20°), green plants (90–150°) and white/grey crockery (unsaturated). A 280° violet is ≥ 60° of
  hue away from red and wood and ≥ 40° from typical blues (jeans, uniforms, 220–240°); its green
  channel is ~0, so its saturation stays near 1 under gain and gamma changes, and white-balance
  shifts of ±25 % move its hue by less than 15°. HSV segmentation therefore has a wide margin.
* A white inner disk with the number 1–999 in bold black Hershey Duplex strokes (OpenCV's built-in
  vector font: every machine with the pinned OpenCV draws exactly the same glyphs), except the
  zero, drawn as a plain oval because Hershey's slashed zero reads as an 8 from a few metres. The layout
  depends only on the number of digits (Hershey digits are monospaced), so a digit count fixes the
  text box: it is scaled to fit inside 0.95 of the inner disk, no taller than the disk's radius.
  Three-digit numbers are condensed to `THREE_DIGIT_WIDTH` (0.8) of the font's width: the box's
  diagonal, not its height, limits them, so condensed they print as tall as one- and two-digit
  numbers (24.3 instead of 20.6 px on a 64-px sign). Read at 2–4 m they were the reader's hardest
  case: 0.83 → 0.87 of them read, none misread (`bench/reports/vision.md`). Signs printed for
  three-digit tables before 2026-12-15 must be reprinted.
* Double-sided: the back face is printed as a second, unmirrored copy glued back to back with the
  same "up", so a camera behind the sign reads the number directly (never mirrored). `synth`
  renders the back face that way.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

#: Ring colour in RGB and in OpenCV HSV (H in 0–180).
RING_RGB = (170, 0, 255)
RING_HUE_OPENCV = 140
#: Radius of the white inner disk as a fraction of the sign's outer radius.
RING_INNER_RATIO = 0.76
#: The text box is kept inside this fraction of the inner disk radius.
TEXT_RADIUS_RATIO = 0.95
#: Three-digit numbers are drawn condensed to this fraction of the font's width (see the module doc).
THREE_DIGIT_WIDTH = 0.8
DEFAULT_DIAMETER_M = 0.30
MAX_SIGN_PX = 20_000
MAX_SHEET_PX = 140_000_000   # about an A0 page at 300 dpi (9933 x 14043 px): 420 MB of RGB already
MIN_NUMBER, MAX_NUMBER = 1, 999

_FONT = cv2.FONT_HERSHEY_DUPLEX
_FONT_SCALE = 4.0
_FONT_THICKNESS = 16  # ~15 % of the digit height: a bold stroke that survives blur and distance


def check_number(number) -> int:
    try:
        n = int(number)
    except (TypeError, ValueError):
        raise ValueError(f"a table number must be an integer, got {number!r}") from None
    if n != number and not isinstance(number, str):
        raise ValueError(f"a table number must be an integer, got {number!r}")
    if not MIN_NUMBER <= n <= MAX_NUMBER:
        raise ValueError(f"table numbers run from {MIN_NUMBER} to {MAX_NUMBER}, got {n}")
    return n


@lru_cache(maxsize=1)
def _advance() -> tuple[int, int]:
    """(advance width, height) of a digit at the large scale (getTextSize costs milliseconds)."""
    (adv, h), _ = cv2.getTextSize("8", _FONT, _FONT_SCALE, _FONT_THICKNESS)
    return int(adv), int(h)


@lru_cache(maxsize=128)
def _glyph(ch: str) -> np.ndarray:
    """One digit drawn at the large scale in a cell of one advance width (white ink on black)."""
    adv, h = _advance()
    pad = _FONT_THICKNESS // 2 + 2
    cell = np.zeros((h + 2 * pad, adv + 2 * pad), np.uint8)
    if ch == "0":
        # Hershey's zero is slashed, and at a distance a slashed 0 reads as an 8: draw a plain oval
        # in the box the font's own zero occupies.
        probe = np.zeros_like(cell)
        cv2.putText(probe, "0", (pad, h + pad), _FONT, _FONT_SCALE, 255, _FONT_THICKNESS, cv2.LINE_AA)
        ys, xs = np.nonzero(probe > 127)
        half = _FONT_THICKNESS / 2.0
        centre = ((xs.min() + xs.max()) / 2.0, (ys.min() + ys.max()) / 2.0)
        axes = ((xs.max() - xs.min()) / 2.0 - half + 0.5, (ys.max() - ys.min()) / 2.0 - half + 0.5)
        sh = 4
        cv2.ellipse(cell, (int(round(centre[0] * 16)), int(round(centre[1] * 16))),
                    (int(round(axes[0] * 16)), int(round(axes[1] * 16))), 0, 0, 360, 255,
                    _FONT_THICKNESS, cv2.LINE_AA, sh)
    else:
        cv2.putText(cell, ch, (pad, h + pad), _FONT, _FONT_SCALE, 255, _FONT_THICKNESS, cv2.LINE_AA)
    return cell


@lru_cache(maxsize=64)
def _text_canvas(text: str) -> np.ndarray:
    """The number drawn once at a large scale (white ink on black, uint8); its box is the digits'
    advance widths (Hershey digits are monospaced), so the layout depends only on the digit count."""
    adv, h = _advance()
    pad = _FONT_THICKNESS // 2 + 2  # just enough to hold the stroke's half-width
    canvas = np.zeros((h + 2 * pad, len(text) * adv + 2 * pad), np.uint8)
    for j, ch in enumerate(text):
        g = _glyph(ch)
        region = canvas[:, j * adv:j * adv + g.shape[1]]
        np.maximum(region, g, out=region)
    return canvas


def text_box(n_digits: int, radius_px: float) -> tuple[float, float]:
    """(width, height) in pixels of the text box of an `n_digits` number on a sign of outer radius `radius_px`."""
    canvas = _text_canvas("8" * n_digits)
    aspect = canvas.shape[1] / canvas.shape[0] * (THREE_DIGIT_WIDTH if n_digits == 3 else 1.0)
    r_in = RING_INNER_RATIO * radius_px
    height = min(r_in, 2.0 * TEXT_RADIUS_RATIO * r_in / np.hypot(aspect, 1.0))
    return aspect * height, height


def render_sign(number: int, size_px: int) -> np.ndarray:
    """The printable sign of table `number` as an (size_px, size_px, 4) uint8 RGBA image."""
    return _render_text_sign(str(check_number(number)), size_px)


def render_digit_sign(n_digits: int, position: int, digit: str, size_px: int) -> np.ndarray:
    """The sign of an `n_digits` number with only the digit at `position` (0 = leftmost) printed:
    the same layout, glyph and resampling as `render_sign`, so a digit template is exactly that
    digit's ink on the printed sign (the digit-level reader's templates, see `ocr`)."""
    if not 1 <= int(n_digits) <= len(str(MAX_NUMBER)) or not 0 <= int(position) < int(n_digits):
        raise ValueError(f"no digit {position} in a {n_digits}-digit number")
    if len(digit) != 1 or digit not in "0123456789":
        raise ValueError(f"a digit is one of 0-9, got {digit!r}")
    text = [" "] * int(n_digits)
    text[int(position)] = digit
    return _render_text_sign("".join(text), size_px)


def _render_text_sign(text: str, size_px: int) -> np.ndarray:
    size = int(size_px)
    if size < 16:
        raise ValueError("a sign needs at least 16 pixels")
    if size > MAX_SIGN_PX:   # 20,000 px is 1.7 m at 300 dpi; larger is a typo, and gigabytes of memory
        raise ValueError(f"a sign of {size} px is more than anyone prints (at most {MAX_SIGN_PX} px)")
    ss, rgb_blank, alpha, a, a_small = _blank_sign(size)
    rgb = rgb_blank.copy()
    x0, y0, tw_i, th_i = _print_text(rgb, text)
    if ss == 1:
        return np.dstack([rgb, alpha])
    # Resize premultiplied colour so the transparent outside does not bleed into the edge. An
    # output pixel is the mean of its ss×ss block, so only the blocks under the text are resized:
    # the rest is the blank sign's (the same numbers).
    out = _blank_small(size).copy()
    bx0, by0 = x0 // ss, y0 // ss
    bx1, by1 = -(-(x0 + tw_i) // ss), -(-(y0 + th_i) // ss)
    block = (slice(by0 * ss, by1 * ss), slice(bx0 * ss, bx1 * ss))
    pm = cv2.resize(rgb[block].astype(np.float32) * a[block], (bx1 - bx0, by1 - by0), interpolation=cv2.INTER_AREA)
    colour = pm / np.maximum(a_small[by0:by1, bx0:bx1, None], 1e-6)
    out[by0:by1, bx0:bx1, :3] = np.clip(colour + 0.5, 0, 255)
    return out


@lru_cache(maxsize=16)
def _blank_small(size: int) -> np.ndarray:
    """The sign of this size without text (RGBA uint8, read-only): what every sign's pixels are
    outside the blocks its text touches."""
    ss, rgb, alpha, a, a_small = _blank_sign(size)
    pm = cv2.resize(rgb.astype(np.float32) * a, (size, size), interpolation=cv2.INTER_AREA)
    colour = pm / np.maximum(a_small[..., None], 1e-6)
    out = np.empty((size, size, 4), np.uint8)
    out[..., :3] = np.clip(colour + 0.5, 0, 255)
    out[..., 3] = np.clip(a_small * 255.0 + 0.5, 0, 255)
    out.flags.writeable = False
    return out


def _draw_blank_sign(size: int) -> tuple[int, np.ndarray, np.ndarray]:
    """(supersampling factor, RGB uint8, alpha uint8) of a sign of this size without its number,
    drawn at the supersampled size: the violet ring around the white disk."""
    ss = int(max(1, min(4, 2048 // size)))  # supersample small signs for clean anti-aliased edges
    big = size * ss
    c = (big - 1) / 2.0
    radius = big / 2.0
    rgb = np.full((big, big, 3), 255, np.uint8)
    alpha = np.zeros((big, big), np.uint8)
    shift = 4  # sub-pixel circle centres for cv2.circle
    centre = (int(round(c * (1 << shift))), int(round(c * (1 << shift))))
    cv2.circle(alpha, centre, int(round(radius * (1 << shift))), 255, -1, cv2.LINE_AA, shift)
    cv2.circle(rgb, centre, int(round(radius * (1 << shift))), RING_RGB, -1, cv2.LINE_AA, shift)
    cv2.circle(rgb, centre, int(round(RING_INNER_RATIO * radius * (1 << shift))), (255, 255, 255), -1,
               cv2.LINE_AA, shift)
    return ss, rgb, alpha


def _print_text(rgb: np.ndarray, text: str) -> tuple[int, int, int, int]:
    """Prints `text` in black on the white disk of a (supersampled) blank sign `rgb`, in place;
    returns the text box (x0, y0, width, height) in its pixels."""
    big = rgb.shape[0]
    c = (big - 1) / 2.0
    ink = _text_canvas(text)
    tw, th = text_box(len(text), big / 2.0)
    tw_i, th_i = max(1, int(round(tw))), max(1, int(round(th)))
    ink_small = cv2.resize(ink, (tw_i, th_i), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    x0 = int(round(c - tw_i / 2.0 + 0.5))
    y0 = int(round(c - th_i / 2.0 + 0.5))
    region = rgb[y0:y0 + th_i, x0:x0 + tw_i].astype(np.float32)
    region *= (1.0 - ink_small)[..., None]
    rgb[y0:y0 + th_i, x0:x0 + tw_i] = np.clip(region + 0.5, 0, 255).astype(np.uint8)
    return x0, y0, tw_i, th_i


@lru_cache(maxsize=16)
def _blank_sign(size: int):
    """What every sign of this size shares (the reader's template bank renders 999 of them): the
    supersampling factor, the ring and white disk (RGB uint8, read-only) and the alpha, at the
    supersampled size as uint8 and as float (H, W, 1), and downsampled (float)."""
    ss, rgb, alpha = _draw_blank_sign(size)
    a = alpha[..., None].astype(np.float32) / 255.0
    a_small = cv2.resize(a[..., 0], (size, size), interpolation=cv2.INTER_AREA) if ss > 1 else None
    for arr in (rgb, alpha, a) + ((a_small,) if a_small is not None else ()):
        arr.flags.writeable = False
    return ss, rgb, alpha, a, a_small


def render_sheet(numbers, diameter_m: float = DEFAULT_DIAMETER_M, dpi: int = 300,
                 columns: int = 2) -> np.ndarray:
    """A print sheet (RGB uint8) holding the signs at their physical size at `dpi`, each labelled.

    Each sign is labelled with its table number and diameter, and the sheet carries a 100 mm scale
    bar so a printer's scaling can be checked with a ruler.
    """
    nums = [check_number(n) for n in numbers]
    if not nums:
        raise ValueError("a sheet needs at least one table number")
    if not 0.02 <= diameter_m <= 2.0:
        raise ValueError("sign diameter must be between 0.02 and 2.0 m")
    if not 50 <= dpi <= 1200:
        raise ValueError("dpi must be between 50 and 1200")
    px_per_m = dpi / 0.0254
    d_px = int(round(diameter_m * px_per_m))
    margin = int(round(0.015 * px_per_m))
    label_h = int(round(0.012 * px_per_m))
    if int(columns) < 1:
        raise ValueError(f"columns must be at least 1, got {columns}")
    columns = min(int(columns), len(nums))
    rows = (len(nums) + columns - 1) // columns
    bar_h = int(round(0.02 * px_per_m))
    width = columns * (d_px + margin) + margin
    height = rows * (d_px + label_h + margin) + margin + bar_h
    # Each option has its range, but not their product: check the size before allocating it.
    if d_px > MAX_SIGN_PX:
        raise ValueError(f"a {diameter_m * 1000:.0f} mm sign at {dpi} dpi is {d_px} px, more than anyone prints "
                         f"(at most {MAX_SIGN_PX} px); lower the dpi")
    if width * height > MAX_SHEET_PX:
        raise ValueError(f"a sheet of {len(nums)} sign(s) of {diameter_m * 1000:.0f} mm at {dpi} dpi would be "
                         f"{width} x {height} px ({width * height / 1e6:.0f} Mpx), more than {MAX_SHEET_PX / 1e6:.0f} "
                         f"Mpx (about an A0 page at 300 dpi); put fewer numbers on a sheet or lower the dpi")
    sheet = np.full((height, width, 3), 255, np.uint8)
    font_scale = label_h / 30.0
    thick = max(1, int(round(label_h / 15)))
    for i, n in enumerate(nums):
        r, col = divmod(i, columns)
        x0 = margin + col * (d_px + margin)
        y0 = margin + r * (d_px + label_h + margin)
        sign = render_sign(n, d_px)
        a = sign[..., 3:4].astype(np.float32) / 255.0
        patch = sheet[y0:y0 + d_px, x0:x0 + d_px].astype(np.float32)
        sheet[y0:y0 + d_px, x0:x0 + d_px] = (patch * (1 - a) + sign[..., :3] * a + 0.5).astype(np.uint8)
        label = f"table {n}  -  diameter {diameter_m * 1000:.0f} mm  (print at {dpi} dpi, 100 %)"
        cv2.putText(sheet, label, (x0, y0 + d_px + int(label_h * 0.8)), cv2.FONT_HERSHEY_SIMPLEX,
                    font_scale, (0, 0, 0), thick, cv2.LINE_AA)
    # 100 mm scale bar.
    bar_len = int(round(0.1 * px_per_m))
    by = height - bar_h // 2 - margin // 2
    cv2.rectangle(sheet, (margin, by - thick * 2), (margin + bar_len, by + thick * 2), (0, 0, 0), -1)
    cv2.putText(sheet, "100 mm", (margin + bar_len + margin // 2, by + label_h // 3), cv2.FONT_HERSHEY_SIMPLEX,
                font_scale, (0, 0, 0), thick, cv2.LINE_AA)
    return sheet


def png_with_physical_size(png: bytes, px_per_metre: float) -> bytes:
    """`png` with a pHYs chunk (pixels per metre), so a print dialog or an image viewer sizes
    the sign at its real diameter. OpenCV's encoder writes none; the chunk goes right after
    IHDR, as the PNG specification asks (before IDAT)."""
    import struct
    import zlib
    if png[:8] != b"\x89PNG\r\n\x1a\n" or png[12:16] != b"IHDR":
        raise ValueError("not a PNG starting with IHDR")
    ppm = int(round(px_per_metre))
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)          # unit 1 = metre
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body))
    end_of_ihdr = 8 + 4 + 4 + 13 + 4
    return png[:end_of_ihdr] + chunk + png[end_of_ihdr:]
