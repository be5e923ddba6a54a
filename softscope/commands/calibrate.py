"""``softscope calibrate``: stereo calibration from two cameras' board images or videos."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

NAME = "calibrate"
HELP = "calibrate a stereo pair from ChArUco or chessboard images (folders, globs or videos)"
EXAMPLES = """
softscope calibrate --left calib/left --right calib/right --board board.json --out calib.json
softscope calibrate --left 'data/left[0-9]*.jpg' --right 'data/right[0-9]*.jpg' ...
softscope calibrate ... --export-yaml stereo.yml --export-toml calibration.toml
softscope calibrate --left left.mp4 --right right.mp4 --every 10 ... --rational --json
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--left", required=True, metavar="DIR_OR_VIDEO",
                   help="left camera: image folder, glob pattern (quote it) or video")
    p.add_argument("--right", required=True, metavar="DIR_OR_VIDEO",
                   help="right camera, same instants as --left (paired by name or order)")
    p.add_argument("--board", required=True, metavar="BOARD.json", help="the board file")
    p.add_argument("--out", required=True, metavar="CALIB.json",
                   help="write the cameras and the report here (softscope JSON)")
    p.add_argument("--rational", action="store_true",
                   help="rational distortion model (k1..k6, p1, p2) for wide-angle lenses")
    p.add_argument("--every", type=int, default=1, metavar="K",
                   help="use one frame every K (videos and folders; default 1)")
    p.add_argument("--min-corners", type=int, default=8, metavar="N",
                   help="views with fewer detected corners are rejected (default 8)")
    p.add_argument("--refine", choices=("saddle", "subpix", "none"), default="saddle",
                   help="corner sub-pixel method (default saddle: the most accurate)")
    p.add_argument("--export-yaml", metavar="F",
                   help="also write OpenCV YAML (M1 D1 M2 D2 R T ...)")
    p.add_argument("--export-toml", metavar="F", help="also write aniposelib TOML")


def calibrate_files(left: str | Path, right: str | Path, board: str | Path, out: str | Path, *,
                    rational: bool = False, every: int = 1, min_corners: int = 8,
                    refine: str = "saddle", export_yaml: str | Path | None = None,
                    export_toml: str | Path | None = None, progress: Any = None,
                    detail: Any = None) -> tuple[dict[str, Any], str]:
    """Calibrate a stereo pair from board images/videos and write ``out`` (softscope JSON).

    The Python form of ``softscope calibrate`` (same parameters). ``progress(iterable,
    total=None)`` wraps the per-pair loop; ``detail(str)`` receives per-pair lines.

    Returns
    -------
    (report, text): the calibration report (also saved in ``out``) and the printed summary.
    """
    from calibration.boards import BoardSpec, detect_board
    from calibration.calibrate import calibrate_stereo
    from calibration.group import writable_path
    from calibration.sources import load_item, pair_sources
    from softscope.errors import InputError

    if every < 1:
        raise InputError(f"--every must be >= 1, got {every}")
    for target in (out, export_yaml, export_toml):
        if target:
            writable_path(target)   # parents created now: no calibration lost to a bad path
    board_spec = BoardSpec.read(board)
    pairs = pair_sources(left, right, every=every)
    lefts, rights, names = [], [], []
    it = progress(pairs, total=len(pairs)) if progress else pairs
    for name, li, ri in it:
        for item, acc in ((li, lefts), (ri, rights)):
            acc.append(detect_board(load_item(item), board_spec, refine=refine))
        names.append(name)
        if detail:
            detail(f"  {name}: left {len(lefts[-1]) if lefts[-1] else 0} corners, "
                   f"right {len(rights[-1]) if rights[-1] else 0} corners")
    if not any(d is not None for d in lefts):
        raise InputError(f"{left}: the board ({board}) was not found in any image")
    if not any(d is not None for d in rights):
        raise InputError(f"{right}: the board ({board}) was not found in any image")
    calib = calibrate_stereo(lefts, rights, board_spec, rational=rational,
                             min_corners=min_corners, view_names=names)
    group = calib.group()
    report = calib.report()
    report.update(board=board_spec.to_dict(), left_source=str(left),
                  right_source=str(right), pairs=len(pairs))
    out = Path(out)
    group.save(out, extra={"report": report})
    files = {"calibration": str(out)}
    if export_yaml:
        files["opencv_yaml"] = str(group.to_opencv_yaml(export_yaml))
    if export_toml:
        files["aniposelib_toml"] = str(group.to_aniposelib_toml(export_toml))
    report["files"] = files
    return report, _summary(calib, files, len(pairs))


def run(args: argparse.Namespace, ctx: Any) -> int:
    from calibration.boards import BoardSpec

    board = BoardSpec.read(args.board)
    ctx.info(f"detecting the {board.type} board ({board.squares_x} x {board.squares_y} "
             f"squares) in {args.left} and {args.right}")
    report, text = calibrate_files(
        args.left, args.right, args.board, args.out, rational=args.rational, every=args.every,
        min_corners=args.min_corners, refine=args.refine, export_yaml=args.export_yaml,
        export_toml=args.export_toml, detail=ctx.detail,
        progress=lambda it, total=None: ctx.progress(it, total=total, desc="detect",
                                                     unit="pair"))
    ctx.emit(report, text=text)
    return 0


def _summary(calib: Any, files: dict[str, str], n_pairs: int) -> str:
    lines = [f"stereo calibration ({calib.model} model) from {n_pairs} pairs: "
             f"{calib.n_views} views used, {calib.n_shared_views} seen by both cameras"]
    for cam, rms in ((calib.left, calib.rms_left), (calib.right, calib.rms_right)):
        K = cam.K
        lines.append(f"  {cam.name:<6} RMS {rms:.3f} px   f = ({K[0, 0]:.2f}, {K[1, 1]:.2f}) px"
                     f"   c = ({K[0, 2]:.2f}, {K[1, 2]:.2f}) px")
    lines.append(f"  stereo RMS {calib.stereo_rms:.3f} px   (OpenCV stereoCalibrate with fixed "
                 f"intrinsics: {calib.opencv_stereo_rms:.3f} px)")
    lines.append(f"  baseline {calib.baseline_mm:.3f} mm")
    if calib.rejected:
        lines.append(f"  rejected {len(calib.rejected)} view(s):")
        lines += [f"    {r}" for r in calib.rejected]
    else:
        lines.append("  rejected: none")
    lines += [f"  wrote {v}" for v in files.values()]
    return "\n".join(lines)
