"""Vision commands: sign, sheet, detect, locate, disparity, calibrate (DESIGN.md's CLI contract)."""
from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

from backend.commands import CliError, emit
from backend.files import written_whole
from backend.vision.signs import png_with_physical_size


def _read_image(path: str, what: str = "image"):
    import cv2
    p = Path(path)
    if p.is_dir():
        raise CliError(f"{what} {path} is a directory, not an image file")
    if not p.is_file():
        raise CliError(f"{what} {path} does not exist")
    data = np.fromfile(str(p), dtype=np.uint8)
    if data.size == 0:
        raise CliError(f"{what} {path} is empty")
    img = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if img is None:
        raise CliError(f"{what} {path} is not an image OpenCV can read (corrupt or truncated?)")
    if data[:8].tobytes() == b"\x89PNG\r\n\x1a\n" and not _png_has_end(data.tobytes()):
        raise CliError(f"{what} {path} is a truncated PNG")
    return img


def _png_has_end(data: bytes) -> bool:
    """Whether the PNG's chunks run to an IEND chunk (OpenCV decodes a truncated PNG's first rows
    without complaint). Walked chunk by chunk: bytes after IEND (some tools append them) are fine."""
    import struct
    pos = 8
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        if kind == b"IEND":
            return True
        pos += 12 + length
    return False


def _check_png_out(path: str) -> None:
    """The contract's `--out FILE.png`: refused before rendering for another name (PNG bytes under
    .jpg would mislead every viewer and print shop), or for a directory."""
    p = Path(path)
    if p.is_dir():   # a file-system mistake: exit 1, as when the OS refuses the path
        raise CliError(f"{path} is a directory; give a file name ending in .png", code=1)
    if p.suffix.lower() != ".png":
        raise CliError(f"the output is a PNG (it carries the print resolution): give a file name ending in .png, "
                       f"not {p.name!r}")


def _write_png(path: str, img, px_per_metre: float | None = None) -> None:
    import cv2
    p = Path(path)
    if p.parent and not p.parent.exists():
        raise CliError(f"directory {p.parent} does not exist")
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise CliError(f"cannot encode {path}")
    data = buf.tobytes()
    if px_per_metre is not None:
        data = png_with_physical_size(data, px_per_metre)
    with written_whole(p) as scratch:
        scratch.write_bytes(data)


def _check_output(path: Path) -> None:
    if path.is_dir():
        raise CliError(f"{path} is a directory; give a file name")
    if not path.parent.is_dir():
        raise CliError(f"directory {path.parent} does not exist")


def _numbers(arg):
    if arg is None:
        return None
    try:
        nums = sorted({int(x) for x in re.split(r"[,\s]+", arg.strip()) if x})
    except ValueError:
        raise CliError(f"--numbers must be a comma-separated list of table numbers, got {arg!r}") from None
    if not nums or nums[0] < 1 or nums[-1] > 999:
        raise CliError("table numbers run from 1 to 999")
    return nums


def _load_calib(path):
    from backend.vision.calibration import CalibrationError, StereoCalibration
    try:
        return StereoCalibration.load(path)
    except CalibrationError as exc:
        raise CliError(str(exc)) from None


def cmd_sign(args) -> int:
    import cv2
    from backend.vision.signs import render_sign
    if not (0.02 <= args.diameter <= 2.0):
        raise CliError(f"--diameter is the printed sign's diameter in metres (0.02-2), got {args.diameter}")
    _check_png_out(args.out)
    try:
        rgba = render_sign(args.number, args.size)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    _write_png(args.out, cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA), px_per_metre=args.size / args.diameter)
    emit({"number": args.number, "out": args.out, "size_px": args.size, "diameter_m": args.diameter}, args.json,
         f"wrote sign {args.number} to {args.out} ({args.diameter * 100:.0f} cm across when printed at its size)")
    return 0


def cmd_sheet(args) -> int:
    import cv2
    from backend.vision.signs import render_sheet
    _check_png_out(args.out)
    try:
        sheet = render_sheet(args.numbers, diameter_m=args.diameter, dpi=args.dpi, columns=args.columns)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    _write_png(args.out, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), px_per_metre=args.dpi / 0.0254)
    emit({"numbers": args.numbers, "out": args.out, "dpi": args.dpi, "diameter_m": args.diameter}, args.json,
         f"wrote {len(args.numbers)} signs at {args.dpi} dpi to {args.out}")
    return 0


def _transparent_margin(path: str, img):
    """For a cut-out (an RGBA image with transparent pixels on its border, such as `tableside sign`'s
    own PNG, whose disk touches the edges only at four points): the picture on white with a white
    margin, and the margin's width; else (img, 0).
    A sign touching the image's edge counts as cut off and is never read, but around a cut-out
    there is nothing, not an unseen rest of the sign."""
    import cv2
    rgba = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if rgba is None or rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.shape[:2] != img.shape[:2]:
        return img, 0
    alpha = rgba[..., 3]
    border = np.concatenate([alpha[0], alpha[-1], alpha[:, 0], alpha[:, -1]])
    if alpha.max() == 0 or border.min() > 0:
        return img, 0
    a = (alpha.astype(np.float32) / float(np.iinfo(alpha.dtype).max))[..., None]
    on_white = (img.astype(np.float32) * a + 255.0 * (1.0 - a) + 0.5).astype(np.uint8)
    pad = max(8, int(0.1 * max(img.shape[:2])))
    return cv2.copyMakeBorder(on_white, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=(255, 255, 255)), pad


def cmd_detect(args) -> int:
    from backend.vision.locate import detect
    img = _read_image(args.image)
    img, pad = _transparent_margin(args.image, img)
    try:
        dets = detect(img, numbers=_numbers(args.numbers))
    except ValueError as exc:   # e.g. an image too small to hold a sign
        raise CliError(f"{args.image}: {exc}") from None
    out = [d.to_json() for d in dets]
    for o in out:   # in the given image's pixels
        o["center_px"] = [round(o["center_px"][0] - pad, 3), round(o["center_px"][1] - pad, 3)]
    emit(out, args.json, "\n".join(f"{o['number']} at {o['center_px']} r={o['radius_px']}" for o in out) or "no signs")
    return 0


IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp"}


def _pairs_in(directory: str):
    """(name, left, right) for every NAME_left.<image> with its NAME_right.<image> in `directory`.
    Files that are not images (NAME_right.bak, NAME_left.json) are not candidates; a name with two
    left or two right images is an error, not a silent pick."""
    d = Path(directory)
    if not d.is_dir():
        raise CliError(f"--pairs {directory} is not a directory")
    eyes: dict[str, dict[str, list[Path]]] = {}
    for f in d.iterdir():
        if not f.is_file() or f.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        for eye in ("left", "right"):
            if f.stem.endswith("_" + eye):
                eyes.setdefault(f.stem[: -len(eye) - 1], {"left": [], "right": []})[eye].append(f)
    pairs = []
    for name in sorted(eyes):
        lefts, rights = sorted(eyes[name]["left"]), sorted(eyes[name]["right"])
        if not lefts:
            continue   # a right image alone is not a pair (and not worth failing the run)
        for eye, files in (("left", lefts), ("right", rights)):
            if len(files) > 1:
                raise CliError(f"{name} has {len(files)} {eye} images ({', '.join(f.name for f in files)}); keep one")
        if not rights:
            raise CliError(f"{lefts[0].name} has no matching {name}_right image")
        pairs.append((name, str(lefts[0]), str(rights[0])))
    if not pairs:
        raise CliError(f"no NAME_left.png / NAME_right.png pairs in {directory}")
    return pairs


def cmd_locate(args) -> int:
    from backend.vision.calibration import CalibrationError
    from backend.vision.locate import locate
    calib = _load_calib(args.calib)
    if args.pairs:
        if args.images:
            raise CliError("give either --pairs DIR or LEFT RIGHT, not both")
        pairs = _pairs_in(args.pairs)
    else:
        if len(args.images) != 2:
            raise CliError("give LEFT RIGHT images (or --pairs DIR)")
        pairs = [(Path(args.images[0]).stem.removesuffix("_left"), args.images[0], args.images[1])]
    numbers = _numbers(args.numbers)
    result = {}
    for name, lpath, rpath in pairs:
        left, right = _read_image(lpath, "left image"), _read_image(rpath, "right image")
        if left.shape != right.shape:
            raise CliError(f"{name}: left is {left.shape[1]}x{left.shape[0]} but right is "
                           f"{right.shape[1]}x{right.shape[0]}")
        try:
            obs = locate(left, right, calib, numbers=numbers, rectified=args.rectified)
        except (CalibrationError, ValueError) as exc:
            raise CliError(f"{name}: {exc}") from None
        # DESIGN.md's observation always has a position: a sign found without a stereo match
        # (at the image edge, hidden in the right eye) is said on stderr instead.
        for o in obs:
            if o.position is None:
                print(f"tableside locate: warning: {name}: a sign at ({o.center_px[0]:.1f}, {o.center_px[1]:.1f}) px "
                      "was seen but could not be ranged (no stereo match); left out", file=sys.stderr)
        result[name] = [o.to_json() for o in obs if o.position is not None]
    lines = [f"{k}: " + ", ".join(f"{o['number']}@{o['position']}" for o in v) for k, v in result.items()]
    emit(result, args.json, "\n".join(lines))
    return 0


def cmd_disparity(args) -> int:
    from backend.vision.disparity import dense_disparity
    left, right = _read_image(args.left, "left image"), _read_image(args.right, "right image")
    if left.shape != right.shape:
        raise CliError(f"left is {left.shape[1]}x{left.shape[0]} but right is {right.shape[1]}x{right.shape[0]}")
    if args.calib:
        calib = _load_calib(args.calib)
        try:
            left, right = calib.rectify(left, right)
        except ValueError as exc:
            raise CliError(str(exc)) from None
    try:
        d = dense_disparity(left, right, max_disparity=args.max_disparity, block=args.block)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    out = Path(args.out)
    if not out.parent.exists():
        raise CliError(f"directory {out.parent} does not exist")
    # Written to exactly the path given: np.save(path) would append ".npy" to any other name
    # and the reported file would not exist.
    with written_whole(out) as scratch, open(scratch, "wb") as fh:
        np.save(fh, d)
    valid = float(np.isfinite(d).mean())
    emit({"out": str(out), "shape": list(d.shape), "valid_fraction": round(valid, 4)}, args.json,
         f"wrote {d.shape[1]}x{d.shape[0]} disparity to {out} ({valid:.0%} valid)")
    return 0


def cmd_calibrate(args) -> int:
    from backend.vision.calibration import CalibrationError
    from backend.vision.chessboard import calibrate_stereo
    m = re.fullmatch(r"(\d+)x(\d+)", args.board)
    if not m:
        raise CliError("--board must be COLSxROWS of inner corners, e.g. 9x6")
    board = (int(m.group(1)), int(m.group(2)))
    outputs = [Path(args.out)]
    if args.camera_info:
        base = Path(args.camera_info)
        outputs += [base.with_name(base.name + "_left.yaml"), base.with_name(base.name + "_right.yaml")]
    for out in outputs:   # before minutes of corner finding, and before any of them is written
        _check_output(out)
    pairs = [(_read_image(lp, "left image"), _read_image(rp, "right image")) for _n, lp, rp in _pairs_in(args.pairs)]
    try:
        calib, report = calibrate_stereo(pairs, board=board, square_m=args.square)
    except CalibrationError as exc:
        raise CliError(str(exc)) from None
    calib.save(args.out)
    if args.camera_info:
        calib.save_camera_info(outputs[1], outputs[2])
    report["out"] = args.out
    emit(report, args.json, f"reprojection error {report['rms_px']:.3f} px over {report['pairs_used']} pairs; "
                            f"baseline {report['baseline_m'] * 1000:.1f} mm; wrote {args.out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("sign", help="render the printable sign of one table")
    p.add_argument("number", type=int)
    p.add_argument("--out", required=True)
    p.add_argument("--size", type=int, default=1024, help="pixels across (default 1024)")
    p.add_argument("--diameter", type=float, default=0.30,
                   help="printed diameter in metres, the map's sign_diameter (default 0.30); stored in the PNG")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_sign)

    p = sub.add_parser("sheet", help="a 300-dpi print sheet of several signs at physical size")
    p.add_argument("numbers", type=int, nargs="+")
    p.add_argument("--out", required=True)
    p.add_argument("--diameter", type=float, default=0.30, help="sign diameter in metres (default 0.30)")
    p.add_argument("--dpi", type=int, default=300)
    p.add_argument("--columns", type=int, default=2)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_sheet)

    p = sub.add_parser("detect", help="signs and their numbers in one image")
    p.add_argument("image")
    p.add_argument("--numbers", help="only these table numbers (comma-separated), e.g. the map's")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_detect)

    p = sub.add_parser("locate", help="signs in stereo pairs, positions in the camera frame")
    p.add_argument("images", nargs="*", metavar="LEFT RIGHT")
    p.add_argument("--calib", required=True)
    p.add_argument("--pairs", help="directory of NAME_left.png / NAME_right.png")
    p.add_argument("--rectified", action="store_true", help="the images are already rectified")
    p.add_argument("--numbers", help="only these table numbers (comma-separated)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_locate)

    p = sub.add_parser("disparity", help="dense NCC disparity of a rectified pair (NaN invalid)")
    p.add_argument("left")
    p.add_argument("right")
    p.add_argument("--out", required=True)
    p.add_argument("--max-disparity", type=int, default=64)
    p.add_argument("--block", type=int, default=9)
    p.add_argument("--calib", help="rectify raw images with this calibration first")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_disparity)

    p = sub.add_parser("calibrate", help="stereo calibration from chessboard pairs")
    p.add_argument("--pairs", required=True, help="directory of NAME_left.png / NAME_right.png")
    p.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    p.add_argument("--square", type=float, default=0.025, help="square side in metres (default 0.025)")
    p.add_argument("--out", required=True)
    p.add_argument("--camera-info", help="also write ROS camera_info YAML as PREFIX_left/right.yaml")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_calibrate)
