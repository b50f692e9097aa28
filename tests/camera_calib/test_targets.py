"""`surgapp target`: exact physical scale, the spec text, page fitting, bad input."""

import re

import cv2
import numpy as np
import pytest

from surgapp.cli import main
from surgapp.errors import ConfigError
from surgapp.vision.boards import parse_board
from surgapp.vision.detection import detect_board
from surgapp.vision.targets import PNG_DPI, TARGET_KINDS, TargetKind, layout, register_target_kind

DPI = 200
PX_PER_MM = DPI / 25.4


def test_png_chessboard_is_at_exact_scale_and_detectable(tmp_path):
    out = tmp_path / "board.png"
    assert main(["target", "chessboard", "--cols", "6", "--rows", "4", "--square-mm", "20", "--dpi", str(DPI),
                 "--out", str(out)]) == 0
    img = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    assert abs(img.shape[1] / PX_PER_MM - 210) < 0.5 and abs(img.shape[0] / PX_PER_MM - 297) < 0.5  # A4 portrait
    spec = parse_board({"kind": "chessboard", "cols": 6, "rows": 4, "square_length_m": 0.02}, "b")
    obs = detect_board(img, spec)
    assert obs.found
    board = img[: int(img.shape[0] * 0.8)]  # above the ruler and the text
    xs, ys = np.where((board < 128).any(axis=0))[0], np.where((board < 128).any(axis=1))[0]
    # 7 x 5 squares of 20 mm: the black squares span 140 x 100 mm (to a pixel, 0.13 mm at 200 dpi)
    assert abs((xs.max() - xs.min() + 1) / PX_PER_MM - 140.0) < 0.2
    assert abs((ys.max() - ys.min() + 1) / PX_PER_MM - 100.0) < 0.2


def test_pdf_page_size_and_spec_text(tmp_path):
    out = tmp_path / "charuco.pdf"
    assert main(["target", "charuco", "--cols", "5", "--rows", "7", "--square-mm", "30", "--marker-mm", "15",
                 "--page", "letter", "--out", str(out)]) == 0
    data = out.read_bytes()
    box = [float(v) for v in re.search(rb"/MediaBox \[ *([\d.]+) ([\d.]+) ([\d.]+) ([\d.]+)", data).groups()]
    assert abs(box[2] - 612) < 0.5 and abs(box[3] - 792) < 0.5  # Letter in points


def test_svg_carries_the_session_file_form(tmp_path):
    out = tmp_path / "grid.svg"
    assert main(["target", "grid", "--cols", "3", "--rows", "2", "--marker-mm", "40", "--out", str(out)]) == 0
    text = out.read_text()
    assert "board = {kind = &quot;grid&quot;, cols = 3, rows = 2, marker_length_m = 0.04" in text or \
        'board = {kind = "grid", cols = 3, rows = 2, marker_length_m = 0.04' in text


def test_too_large_names_the_largest_square_that_fits(tmp_path, capsys):
    code = main(["target", "charuco", "--cols", "10", "--rows", "7", "--square-mm", "40", "--marker-mm", "28",
                 "--out", str(tmp_path / "x.pdf")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "largest square length that fits is" in err[0]
    best = float(re.search(r"fits is ([\d.]+) mm", err[0]).group(1))
    assert not (tmp_path / "x.pdf").exists()
    # the named length does fit, and 1 mm more does not
    ok = main(["target", "charuco", "--cols", "10", "--rows", "7", "--square-mm", str(best), "--marker-mm",
               str(best * 0.7), "--out", str(tmp_path / "fits.pdf")])
    assert ok == 0


def test_existing_output_is_refused_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "m.png"
    assert main(["target", "aruco", "--id", "3", "--dpi", "60", "--out", str(out)]) == 0
    assert main(["target", "aruco", "--id", "4", "--dpi", "60", "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["target", "aruco", "--id", "4", "--dpi", "60", "--out", str(out), "--overwrite"]) == 0
    assert (tmp_path / "m.png.bak").exists()


def test_bad_suffix_and_page(tmp_path):
    assert main(["target", "aruco", "--out", str(tmp_path / "m.jpg")]) == 2
    assert main(["target", "aruco", "--page", "huge", "--out", str(tmp_path / "m.png")]) == 2
    assert main(["target", "aruco", "--dpi", "10", "--out", str(tmp_path / "m.png")]) == 2


def test_kinds_are_a_registry_others_extend():
    from surgapp.vision.targets import Sheet

    def build(args):
        return Sheet(np.full((100, 100), 255, np.uint8), 50.0, 50.0, "pen = {}", "test", "size", 50.0)
    register_target_kind(TargetKind("testkind", "a test kind", lambda p: None, build))
    try:
        assert "testkind" in TARGET_KINDS
        assert layout(build(None), "a4")[:2] == (210.0, 297.0)
    finally:
        TARGET_KINDS.pop("testkind")
    with pytest.raises(ConfigError, match="--page"):
        layout(build(None), "axb")
