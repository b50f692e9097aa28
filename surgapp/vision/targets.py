"""Printable calibration targets at exact physical scale: ArUco markers, grid boards, ChArUco boards,
chessboards and circle grids on A4, Letter or any page, with a 100 mm check ruler and the board's spec
printed in the form a session file takes (``surgapp target KIND ... --out FILE.pdf|png|svg``).

The page is one matplotlib figure of the page's size whose axes span it in millimetres, so every length
drawn is the length printed (at "actual size" / 100 %); the board is drawn by ``BoardSpec.render`` at
20 px/mm and placed with ``interpolation = "none"`` (vector outputs embed the pixels unresampled).  A
board that does not fit the page (portrait or landscape) is refused with the largest square (or marker)
length that fits.

Kinds are a registry (``TARGET_KINDS``); another package adds its own (the dodecapen plugin's sheets) with
``register_target_kind`` from a module named under the entry-point group ``surgapp.targets``.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from surgapp.errors import ConfigError

PAGES_MM = {"a4": (210.0, 297.0), "letter": (215.9, 279.4), "a3": (297.0, 420.0)}
MARGIN_MM = 8.0  # printers' unprintable border, and a little more
FOOTER_MM = 16.0  # ruler + spec text below the board
MAX_QUIET_MM = 10.0  # the white quiet zone printed around a board: its default (a square, half a square, a
                     # quarter marker) but at most this, so a full-page board keeps room (the paper is white anyway)
PX_PER_MM = 10  # board raster: 0.1 mm (254 dpi: a print's edges land within 0.05 mm), whole pixels for
                # any length given to 0.1 mm
SUFFIXES = (".pdf", ".png", ".svg")
PNG_DPI = 600
ENTRY_POINT_GROUP = "surgapp.targets"
#: The quiet zone the detectors want, in units of the board's scale length (a square, or a marker).
QUIET_RATIO = {"aruco": 0.25, "grid": 0.25, "charuco": 0.5, "chessboard": 1.0, "circles": 1.0}


@dataclass(frozen=True)
class Sheet:
    """What one kind puts on the page: a grey image of known physical size, and the text describing it."""

    image: np.ndarray  # uint8 (H, W), 0 black .. 255 white, quiet zone included
    width_mm: float  # of the image, quiet zone included
    height_mm: float
    spec: str  # the session-file form, e.g. 'board = {kind = "charuco", ...}'
    title: str
    scale_key: str  # the length argument that scales the board (named in the "does not fit" message)
    scale_mm: float  # its value
    quiet_mm: float = 0.0  # quiet zone width on each side
    quiet_ratio: float = 0.0  # default quiet zone / scale length (before the MAX_QUIET_MM cap)

    def size_at(self, scale_mm: float) -> tuple[float, float]:
        """(width, height) in mm, quiet zone included, were the board built with ``scale_mm``."""
        k = scale_mm / self.scale_mm
        q = min(self.quiet_ratio * scale_mm, MAX_QUIET_MM) if self.quiet_ratio else self.quiet_mm * k
        return (self.width_mm - 2 * self.quiet_mm) * k + 2 * q, (self.height_mm - 2 * self.quiet_mm) * k + 2 * q


@dataclass(frozen=True)
class TargetKind:
    """A printable kind: its command-line arguments (``add_arguments(parser)``) and how to build its sheet."""

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    build: Callable[[argparse.Namespace], Sheet]


TARGET_KINDS: dict[str, TargetKind] = {}


def register_target_kind(kind: TargetKind) -> None:
    """Add (or replace) a printable kind."""
    TARGET_KINDS[kind.name] = kind


# ------------------------------------------------------------------------------------------ the command

def target_command(argv: Sequence[str]) -> int:
    """``surgapp target KIND [options] --out FILE``: write the sheet; ConfigError (exit 2) for bad input."""
    _load_extensions()
    parser = _parser()
    try:
        args = parser.parse_args(list(argv))
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 0
    sheet = TARGET_KINDS[args.kind].build(args)
    if not 50 <= args.dpi <= 2400:
        raise ConfigError(f"--dpi: {args.dpi} is outside 50..2400")
    path = write_sheet(sheet, args.out, page=args.page, overwrite=args.overwrite, dpi=args.dpi)
    print(f"wrote {path}: {sheet.title}, {sheet.width_mm:g} x {sheet.height_mm:g} mm on {args.page}; print at "
          f"actual size (100 %) and check the ruler")
    return 0


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"surgapp target: {message} (see `{self.prog} --help`)\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="surgapp target", description="Write a printable calibration target at exact scale.")
    sub = p.add_subparsers(dest="kind", metavar="KIND", required=True, parser_class=_Parser)
    for kind in TARGET_KINDS.values():
        k = sub.add_parser(kind.name, help=kind.help)
        kind.add_arguments(k)
        k.add_argument("--out", type=Path, required=True, metavar="FILE", help="FILE.pdf, FILE.png or FILE.svg")
        k.add_argument("--page", default="a4", help="a4, letter, a3, or WIDTHxHEIGHT in mm (e.g. 300x400)")
        k.add_argument("--overwrite", action="store_true", help="replace FILE (the old one is kept as .bak)")
        k.add_argument("--dpi", type=int, default=PNG_DPI, help=f"PNG resolution (default {PNG_DPI})")
    return p


def _load_extensions() -> None:
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            ep.load()
        except Exception as exc:  # noqa: BLE001 - a broken extension must not hide the built-in kinds
            print(f"surgapp target: kind module {ep.value} failed to load ({type(exc).__name__}: {exc})",
                  file=sys.stderr)


# ------------------------------------------------------------------------------------------ the page

def page_size(page: str) -> tuple[float, float]:
    """Portrait (width, height) in mm of a page name or WIDTHxHEIGHT (mm)."""
    key = page.lower()
    if key in PAGES_MM:
        return PAGES_MM[key]
    try:
        w, h = (float(v) for v in key.split("x"))
    except ValueError:
        raise ConfigError(f"--page: {page!r} is not a4, letter, a3 or WIDTHxHEIGHT in mm (e.g. 300x400)") from None
    if not (50 <= w <= 2000 and 50 <= h <= 2000):
        raise ConfigError(f"--page: {page!r}: give the page in millimetres, 50..2000 per side")
    return min(w, h), max(w, h)


def layout(sheet: Sheet, page: str) -> tuple[float, float, bool]:
    """(page width, page height, landscape) in mm for the sheet, or ConfigError with the largest scale that fits."""
    pw, ph = page_size(page)
    for w, h, landscape in ((pw, ph, False), (ph, pw, True)):
        if sheet.width_mm <= w - 2 * MARGIN_MM and sheet.height_mm <= h - 2 * MARGIN_MM - FOOTER_MM:
            return w, h, landscape
    best = 0.0
    for w, h in ((pw, ph), (ph, pw)):
        lo, hi = 0.0, sheet.scale_mm
        for _ in range(50):  # bisection: the quiet zone's cap makes the size piecewise linear in the scale
            mid = (lo + hi) / 2
            sw, sh = sheet.size_at(mid)
            lo, hi = (mid, hi) if sw <= w - 2 * MARGIN_MM and sh <= h - 2 * MARGIN_MM - FOOTER_MM else (lo, mid)
        best = max(best, lo)
    best = math.floor(best * 2) / 2  # to 0.5 mm
    raise ConfigError(f"the {sheet.title} is {sheet.width_mm:.0f} x {sheet.height_mm:.0f} mm with its quiet zone and "
                      f"does not fit {page} ({pw:g} x {ph:g} mm, {MARGIN_MM:g} mm margins, ruler and text below); the "
                      f"largest {sheet.scale_key} that fits is {best:g} mm (scale the other lengths alike), or use a "
                      f"larger --page")


def write_sheet(sheet: Sheet, out: Path, *, page: str = "a4", overwrite: bool = False, dpi: int = PNG_DPI) -> Path:
    """Lay the sheet out on the page and write it atomically (never replacing a file unless ``overwrite``)."""
    import io

    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    from surgapp.results.fileio import FileExistsRefused, atomic_write_bytes

    out = Path(out).expanduser()
    if out.suffix.lower() not in SUFFIXES:
        raise ConfigError(f"--out: {out.name!r} needs one of the suffixes {', '.join(SUFFIXES)}")
    if out.exists() and not overwrite:
        raise ConfigError(f"--out: {out} exists; choose another name or pass --overwrite (the old file is kept as "
                          f"{out.name}.bak)")
    w, h, _ = layout(sheet, page)
    fig = plt.figure(figsize=(w / 25.4, h / 25.4))
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, w)
    ax.set_ylim(0, h)
    ax.set_axis_off()
    x0 = (w - sheet.width_mm) / 2
    y0 = MARGIN_MM + FOOTER_MM + (h - 2 * MARGIN_MM - FOOTER_MM - sheet.height_mm) / 2
    ax.imshow(sheet.image, cmap="gray", vmin=0, vmax=255, interpolation="none",
              extent=(x0, x0 + sheet.width_mm, y0, y0 + sheet.height_mm))
    _ruler(ax, MARGIN_MM, MARGIN_MM + 10.0)
    ax.text(MARGIN_MM, MARGIN_MM + 6.0, sheet.spec, family="monospace", fontsize=6.0, va="top", wrap=True)
    ax.text(MARGIN_MM, MARGIN_MM + 0.5, f"{sheet.title}. Print at actual size (100 %, no fit-to-page): the ruler must "
            f"measure 100 mm. Glue flat on a rigid board.", fontsize=6.5, va="bottom")
    buf = io.BytesIO()
    fig.savefig(buf, format=out.suffix.lower()[1:], dpi=dpi)
    plt.close(fig)
    try:
        return atomic_write_bytes(out, buf.getvalue(), overwrite=overwrite)
    except FileExistsRefused as exc:
        raise ConfigError(f"--out: {exc}") from None


def _ruler(ax, x: float, y: float) -> None:
    """A 100 mm ruler with its left end at (x, y): ticks every mm, longer every 5 and 10 mm, numbered by 10."""
    ax.plot([x, x + 100], [y, y], color="black", lw=0.6)
    for mm in range(101):
        length = 3.0 if mm % 10 == 0 else 2.0 if mm % 5 == 0 else 1.2
        ax.plot([x + mm, x + mm], [y, y + length], color="black", lw=0.3)
        if mm % 10 == 0:
            ax.text(x + mm, y + 3.4, str(mm), fontsize=5, ha="center", va="bottom")
    ax.text(x + 103, y, "100 mm check ruler", fontsize=6, va="center")


# ------------------------------------------------------------------------------------------ built-in kinds

def _board_sheet(table: dict, title: str, scale_key: str) -> Sheet:
    from surgapp.vision.boards import parse_board
    spec = parse_board(table, "target")
    module_mm = 1000.0 * spec.module_length
    ratio = QUIET_RATIO[spec.kind]
    quiet_mm = math.floor(min(ratio * module_mm, MAX_QUIET_MM) * PX_PER_MM) / PX_PER_MM
    try:
        image = spec.render(PX_PER_MM * 1000.0, margin_m=quiet_mm / 1000.0)
    except ValueError as exc:
        raise ConfigError(f"target: {exc}; give lengths in steps of {1 / PX_PER_MM:g} mm") from None
    h, w = image.shape[:2]
    body = ", ".join(f"{k} = {_toml(v)}" for k, v in spec.to_table().items() if k != "name")
    return Sheet(image, w / PX_PER_MM, h / PX_PER_MM, f"board = {{{body}}}", title, scale_key, module_mm,
                 quiet_mm, ratio)


def _toml(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _mm(args: argparse.Namespace, key: str) -> float:
    value = getattr(args, key)
    if value is None or not value > 0:
        raise ConfigError(f"--{key.replace('_', '-')}: expected a length in mm > 0, got {value!r}")
    return value / 1000.0


def _grid_args(p: argparse.ArgumentParser, cols: int, rows: int, what: str) -> None:
    p.add_argument("--cols", type=int, default=cols, help=f"{what} across")
    p.add_argument("--rows", type=int, default=rows, help=f"{what} down")


def _dict_args(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument("--dictionary", default=default, help=f"ArUco dictionary (default {default})")


def _chessboard_args(p: argparse.ArgumentParser) -> None:
    _grid_args(p, 9, 6, "INNER corners")
    p.add_argument("--square-mm", type=float, default=25.0, help="square side (mm)")


def _chessboard(args: argparse.Namespace) -> Sheet:
    return _board_sheet({"kind": "chessboard", "cols": args.cols, "rows": args.rows,
                         "square_length_m": _mm(args, "square_mm")},
                        f"chessboard {args.cols} x {args.rows} inner corners ({args.cols + 1} x {args.rows + 1} "
                        f"squares of {args.square_mm:g} mm)", "square length")


def _charuco_args(p: argparse.ArgumentParser) -> None:
    _grid_args(p, 5, 7, "squares")
    p.add_argument("--square-mm", type=float, default=40.0, help="square side (mm)")
    p.add_argument("--marker-mm", type=float, default=20.0, help="marker side (mm)")
    _dict_args(p, "DICT_6X6_250")
    p.add_argument("--legacy", action="store_true", help="OpenCV < 4.6 / calib.io pattern (even row counts)")


def _charuco(args: argparse.Namespace) -> Sheet:
    return _board_sheet({"kind": "charuco", "cols": args.cols, "rows": args.rows,
                         "square_length_m": _mm(args, "square_mm"), "marker_length_m": _mm(args, "marker_mm"),
                         "dictionary": args.dictionary, "legacy": args.legacy},
                        f"ChArUco {args.cols} x {args.rows} squares of {args.square_mm:g} mm, markers "
                        f"{args.marker_mm:g} mm, {args.dictionary}", "square length")


def _grid_board_args(p: argparse.ArgumentParser) -> None:
    _grid_args(p, 5, 7, "markers")
    p.add_argument("--marker-mm", type=float, default=30.0, help="marker side (mm)")
    p.add_argument("--separation-mm", type=float, default=6.0, help="gap between markers (mm)")
    p.add_argument("--first-id", type=int, default=0, help="id of the top-left marker")
    _dict_args(p, "DICT_4X4_50")


def _grid_board(args: argparse.Namespace) -> Sheet:
    return _board_sheet({"kind": "grid", "cols": args.cols, "rows": args.rows, "marker_length_m": _mm(args, "marker_mm"),
                         "separation_m": args.separation_mm / 1000.0, "first_id": args.first_id,
                         "dictionary": args.dictionary},
                        f"ArUco grid {args.cols} x {args.rows}, markers {args.marker_mm:g} mm, gaps "
                        f"{args.separation_mm:g} mm, {args.dictionary} from id {args.first_id}", "marker length")


def _aruco_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", type=int, default=0, help="marker id")
    p.add_argument("--marker-mm", type=float, default=50.0, help="side of the black square (mm)")
    _dict_args(p, "DICT_4X4_50")


def _aruco(args: argparse.Namespace) -> Sheet:
    return _board_sheet({"kind": "aruco", "marker_length_m": _mm(args, "marker_mm"), "first_id": args.id,
                         "dictionary": args.dictionary},
                        f"ArUco marker {args.id} of {args.dictionary}, {args.marker_mm:g} mm", "marker length")


def _circles_args(p: argparse.ArgumentParser) -> None:
    _grid_args(p, 4, 11, "circles per row / rows")
    p.add_argument("--square-mm", type=float, default=20.0, help="circle spacing s (mm)")


def _circles(args: argparse.Namespace) -> Sheet:
    return _board_sheet({"kind": "circles", "cols": args.cols, "rows": args.rows,
                         "square_length_m": _mm(args, "square_mm")},
                        f"asymmetric circle grid {args.cols} x {args.rows}, spacing {args.square_mm:g} mm",
                        "spacing")


for _kind in (TargetKind("chessboard", "chessboard (cols x rows INNER corners)", _chessboard_args, _chessboard),
              TargetKind("charuco", "ChArUco board (cols x rows squares)", _charuco_args, _charuco),
              TargetKind("grid", "ArUco grid board", _grid_board_args, _grid_board),
              TargetKind("aruco", "one ArUco marker", _aruco_args, _aruco),
              TargetKind("circles", "asymmetric circle grid", _circles_args, _circles)):
    register_target_kind(_kind)
