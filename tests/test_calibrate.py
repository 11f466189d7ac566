"""`tacmae calibrate-contact`: a round trip on a simulated calibration folder, the folder's
bad inputs, and `--contact FILE` in `prepare`."""

import dataclasses
import itertools
import json

import numpy as np
import pytest

from tacmae_jax.cli import main
from tacmae_jax.config import ContactConfig, SynthConfig
from tacmae_jax.data import calibrate, contact
from tacmae_jax.sim import indenters, synth

# A small grid for the test (the full `calibrate.GRID` takes a few seconds more).
GRID = {"threshold": (1.6, 3.0), "smooth_peak": (4.0, 8.0, 16.0), "smooth_erode": (0, 3)}


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A simulated calibration folder: 6 sphere presses on the domed gel, circles.csv."""
    r = synth.Renderer(SynthConfig(calibration="gelsight", render_hw=(120, 160), render_batch=6))
    return indenters.write_calibration_folder(tmp_path_factory.mktemp("cal"), r, n=6, seed=3)


def test_round_trip_recovers_the_best_grid_point(folder, tmp_path, capsys):
    frames, ref, masks = calibrate.read_folder(folder)
    assert len(frames) == 6 and all(m.shape == frames[0].shape[:2] for m in masks)
    best, iou, base_iou = calibrate.fit(frames, ref, masks, grid=GRID)
    assert iou >= base_iou

    # every grid point scored independently, through the public per-frame detector
    def score(cfg):
        floor = contact.event_floor(frames, ref, cfg)
        return np.mean(
            [
                contact.mask_iou(contact.contact_mask(f, ref, cfg, floor), m)
                for f, m in zip(frames, masks, strict=True)
            ]
        )

    scores = [
        score(dataclasses.replace(ContactConfig(), **dict(zip(GRID, v, strict=True))))
        for v in itertools.product(*GRID.values())
    ]
    assert score(best) >= max(scores) - 0.02, (score(best), max(scores))

    # the CLI writes a file that prepare/synth read back, with the held-out IoU
    out = tmp_path / "contact.json"
    assert main(["calibrate-contact", "--src", str(folder), "--out", str(out), "--folds", "3"]) == 0
    printed = capsys.readouterr()
    assert "held out (3 folds" in printed.out
    doc = json.loads(out.read_text())
    held = doc["held_out"]
    assert held["folds"] == 3 and held["verdict"] in ("holds", "reversed", "unresolved")
    assert held["iou_ci"][0] <= held["iou"] <= held["iou_ci"][1]
    assert held["difference_ci"][0] <= held["difference"] <= held["difference_ci"][1]
    assert ("label more presses" in printed.err) == (held["verdict"] != "holds")
    assert doc["iou"] >= doc["default_iou"] and set(doc["contact"]) == set(
        dataclasses.asdict(ContactConfig())
    )
    from tacmae_jax.config import Config

    cfg = calibrate.with_contact(Config(), out)
    assert json.loads(json.dumps(dataclasses.asdict(cfg.data.contact))) == doc["contact"]
    assert isinstance(cfg.data.contact.channel_weights, tuple)
    # a file written before tex_rel existed was fitted on a detector without it
    del doc["contact"]["tex_rel"], doc["contact"]["edge_width"]
    out.write_text(json.dumps(doc))
    old = calibrate.with_contact(Config(), out).data.contact
    assert old.tex_rel == 0.0 and old.edge_width == 0  # ... and without the edge refinement


def test_held_out_scores_are_fits_without_each_fold(folder):
    # Each press's held-out IoU is its IoU under the settings fitted on the other folds alone:
    # recomputed here fold by fold with the plain `fit` on the remaining presses (which
    # measures their noise floor without the held-out ones: the same choice here) and the
    # public per-frame detector at full size (hence the tolerance). The slope balance, which
    # reads no label, is estimated once from every frame; each fold chooses it or not.
    frames, ref, masks = calibrate.read_folder(folder)
    c = calibrate.calibrate(frames, ref, masks, grid=GRID, edge_grid={}, channel_grid=(), folds=3)
    assert c.folds == 3 and c.held_out.shape == c.base.shape == (6,)
    assert (c.settings, c.iou, c.base_iou) == calibrate.fit(
        frames, ref, masks, grid=GRID, edge_grid={}, channel_grid=()
    )
    balance = contact.slope_balance(frames, ref)
    assert len(balance) == 9
    for f in range(3):
        rest = [i for i in range(6) if i % 3 != f]
        chosen, _, _ = calibrate.fit(
            [frames[i] for i in rest], ref, [masks[i] for i in rest],
            grid=GRID, edge_grid={}, channel_grid=(), balance=balance,
        )
        # the search measures every press against the floor of all of them (labels unused;
        # on the maps of the chosen balance), so the held-out press is scored as it scores it
        floor = contact.event_floor(frames, ref, chosen)
        for i in (i for i in range(6) if i % 3 == f):
            got = contact.mask_iou(contact.contact_mask(frames[i], ref, chosen, floor), masks[i])
            assert c.held_out[i] == pytest.approx(got, abs=0.02), (f, i)
    assert np.mean(c.base) == pytest.approx(c.base_iou)
    # one press cannot be cross-validated
    assert calibrate.calibrate(frames[:1], ref, masks[:1], grid=GRID, folds=5).held_out is None


def _settings_read(fn, module) -> set[str]:
    """The `cfg.<field>` names a function of `module` reads, with those of the module's
    functions it passes `cfg` to (from the source: what the search's reuse relies on)."""
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(fn)))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and getattr(node.value, "id", None) == "cfg":
            names.add(node.attr)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            passes = any(getattr(a, "id", None) == "cfg" for a in node.args)
            callee = getattr(module, node.func.id, None)
            if passes and inspect.isfunction(callee) and callee is not fn:
                names |= _settings_read(callee, module)
    return names


def test_the_stages_the_search_reuses_read_only_their_settings():
    assert _settings_read(contact.smooth_contact, contact) == set(contact.SMOOTH_SETTINGS)
    assert _settings_read(contact.refine_edges, contact) == set(contact.EDGE_SETTINGS)


def test_search_reuse_gives_what_each_setting_detects_alone(folder):
    # after a search has filled its stores of smooth contacts and redrawn edges from other
    # settings, each setting's IoUs equal those of the detector run afresh on the same maps
    frames, ref, masks = calibrate.read_folder(folder)
    s = calibrate._Search(frames, ref, masks, ContactConfig())
    s.fit(np.arange(6), GRID, {"edge_width": (0, 256), "edge_rel": (0.3, 0.5)}, ())
    assert s.smooth and s.refined
    rng = np.random.default_rng(0)
    for _ in range(6):
        pick = {k: v[rng.integers(len(v))] for k, v in calibrate.GRID.items()}
        pick.update(edge_width=256, edge_rel=(0.3, 0.5)[rng.integers(2)])
        cfg = dataclasses.replace(ContactConfig(), **pick)
        maps, floor = s.maps_of(cfg)
        fine = [contact.edge_map(f, ref, cfg) for f in frames]
        want = []
        for i, (t, sm) in enumerate(maps):
            m = contact.refine_edges(contact.detect(t, sm, floor, cfg)[0], fine[i], cfg)
            want.append(contact.mask_iou(m > 0, s.label(i, m.shape)))
        np.testing.assert_array_equal(s.ious(cfg), want)


def test_cli_rejects_negative_folds(folder, tmp_path, capsys):
    bad = ["calibrate-contact", "--src", str(folder), "--out", str(tmp_path / "c.json")]
    assert main([*bad, "--folds", "-1"]) == 2
    assert "--folds -1" in capsys.readouterr().err and not (tmp_path / "c.json").exists()


def test_mask_labels_read_like_circles(folder, tmp_path):
    frames, _, masks = calibrate.read_folder(folder)
    r = synth.Renderer(SynthConfig(calibration="gelsight", render_hw=(120, 160), render_batch=6))
    other = indenters.write_calibration_folder(tmp_path / "m", r, n=6, seed=3, masks=True)
    for f in list(other.iterdir()):  # a copy through macOS: a resource fork beside each file
        (other / f"._{f.name}").write_bytes(b"\x00\x05\x16\x07")
    frames2, _, masks2 = calibrate.read_folder(other)
    assert len(frames2) == 6
    # circles of the same area and centroid as the true masks: close, not equal
    assert np.mean([contact.mask_iou(a, b) for a, b in zip(masks, masks2, strict=True)]) > 0.8


@pytest.mark.parametrize(
    "kind", ["aliases", "no_header", "json_list", "paths_and_stems", "json_map", "json_bom"]
)
def test_circle_labels_in_the_forms_tools_write(folder, tmp_path, kind):
    """The same circles as a labelling tool may write them read as the same masks."""
    import csv
    import shutil

    src = tmp_path / "src"
    shutil.copytree(folder, src)
    _, _, masks = calibrate.read_folder(folder)
    rows = list(csv.DictReader((src / "circles.csv").open()))
    (src / "circles.csv").unlink()
    if kind == "aliases":  # other column names and order, a BOM, a blank line
        lines = ["radius,center_y,center_x,filename", ""]
        lines += [f"{r['r']},{r['y']},{r['x']},{r['file']}" for r in rows]
        (src / "circles.csv").write_text("\ufeff" + "\n".join(lines) + "\n", encoding="utf-8")
    elif kind == "no_header":
        lines = [f"{r['file']}, {r['x']}, {r['y']}, {r['r']}" for r in rows]
        (src / "circles.csv").write_text("\n".join(lines) + "\n")
    elif kind == "json_list":
        doc = [
            {"file": r["file"], "x": float(r["x"]), "y": float(r["y"]), "radius": float(r["r"])}
            for r in rows
        ]
        (src / "circles.json").write_text(json.dumps(doc))
    elif kind == "paths_and_stems":  # a path ending in the name, or the stem alone
        names = [
            "CAL/" + r["file"] if i % 2 else r["file"].rsplit(".", 1)[0] for i, r in enumerate(rows)
        ]
        lines = ["image,x,y,r"] + [
            f"{n},{r['x']},{r['y']},{r['r']}" for n, r in zip(names, rows, strict=True)
        ]
        (src / "circles.csv").write_text("\n".join(lines) + "\n")
    else:  # json_bom: as Windows editors save UTF-8, a BOM first (the CSV reader takes it)
        doc = {r["file"]: [float(r["x"]), float(r["y"]), float(r["r"])] for r in rows}
        bom = "\ufeff" if kind == "json_bom" else ""
        (src / "circles.json").write_text(bom + json.dumps(doc), encoding="utf-8")
    _, _, again = calibrate.read_folder(src)
    assert len(again) == len(masks)
    assert all(np.array_equal(a, b) for a, b in zip(again, masks, strict=True))


@pytest.mark.parametrize(
    "text, word",
    [
        ("file,x,y\np.png,1,2\n", "no column for r"),
        ("file,x,y,r\npress_0.png,1,two,3\n", "line 2: expected file, x, y, r"),
        ("file,x,y,r\n\npress_0.png,1,2\n", "line 3: expected file, x, y, r"),  # a blank line
        ("file,x,y,r\nghost.png,10,10,3\n", "labels name frames that do not exist"),
        ("file,x,y,r\npress_0.png,nan,40,9\n", "line 2: x = nan is not a finite number"),
        ("file,x,y,r\npress_0.png,50,40,inf\n", "line 2: r = inf is not a finite number"),
        ("file,x,y,r\npress_0.png,50,40,9\npress_0.png,60,40,9\n", "line 3: a second circle"),
        ("file,x,y,r\npress_0.png,0.4,0.5,0.06\n", "under 2 px"),  # normalised units
        # no header and a value too many: which four are the circle is a guess
        ("press_0.png,50,40,9,77\n", "line 1: expected file, x, y, r"),
        # one frame by its name and by its stem or a path ending in it (was: "labels name
        # frames that do not exist", of a frame that exists)
        (
            "file,x,y,r\npress_0.png,50,40,9\npress_0,50,40,9\n",
            r"circles.csv: a second circle for press_0.png \(as press_0.png and press_0\)",
        ),
        ("file,x,y,r\nCAL/press_0.png,50,40,9\npress_0.png,50,40,9\n", "a second circle for"),
    ],
)
def test_bad_circle_labels_name_the_line(folder, tmp_path, text, word):
    import shutil

    src = tmp_path / "src"
    shutil.copytree(folder, src)
    (src / "circles.csv").write_text(text)
    with pytest.raises(calibrate.TacMAEError, match=word):
        calibrate.read_folder(src)


@pytest.mark.parametrize(
    "case",
    ["no_labels", "outside", "radius", "size", "no_reference", "bad_contact_file", "src_file"],
)
def test_bad_calibration_input_is_a_one_line_error(folder, tmp_path, capsys, case):
    import shutil

    src = tmp_path / "src"
    shutil.copytree(folder, src)
    args = ["calibrate-contact", "--src", str(src), "--out", str(tmp_path / "c.json")]
    if case == "no_labels":
        (src / "circles.csv").unlink()
        word = "no labelled frames"
    elif case == "outside":
        lines = (src / "circles.csv").read_text().splitlines()
        lines[1] = "press_0.png,150.0,60.0,20.0"
        (src / "circles.csv").write_text("\n".join(lines) + "\n")
        word = "outside"
    elif case == "radius":
        lines = (src / "circles.csv").read_text().splitlines()
        lines[1] = lines[1].rsplit(",", 1)[0] + ",-4"
        (src / "circles.csv").write_text("\n".join(lines) + "\n")
        word = "radius r=-4 is not positive"
    elif case == "size":  # a frame of another size: named, before its circle is checked
        import cv2

        name = (src / "circles.csv").read_text().splitlines()[1].split(",")[0]
        img = cv2.imread(str(src / name))
        cv2.imwrite(str(src / name), img[: img.shape[0] // 2, : img.shape[1] // 2])
        word = f"{name}: {img.shape[1] // 2}x{img.shape[0] // 2}, the reference (reference.png)"
    elif case == "no_reference":
        (src / "reference.png").unlink()
        word = "reference"
    elif case == "src_file":  # the labels' file given for the folder: it exists (was: "does not")
        args[2] = str(src / "circles.csv")
        word = "circles.csv: is a file, not a calibration folder"
    else:
        (tmp_path / "c.json").write_text("{}")
        args = [
            "prepare",
            "--src",
            str(src),
            "--out",
            str(tmp_path / "ds"),
            "--contact",
            str(tmp_path / "c.json"),
        ]
        word = "calibration file"
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and word in err, err


def test_circles_json_naming_a_frame_twice_or_beside_a_csv_is_an_error(folder, tmp_path):
    import shutil

    src = tmp_path / "src"
    shutil.copytree(folder, src)
    (src / "circles.json").write_text('{"press_0.png": [50, 40, 9]}')
    with pytest.raises(calibrate.TacMAEError, match="both circles.csv and circles.json"):
        calibrate.read_folder(src)
    (src / "circles.csv").unlink()
    (src / "circles.json").write_text('{"press_0.png": [50, 40, 9], "press_0.png": [5, 4, 9]}')
    with pytest.raises(calibrate.TacMAEError, match="names press_0.png twice"):
        calibrate.read_folder(src)
    twice = [{"file": "press_0.png", "x": 50, "y": 40, "r": 9}] * 2
    (src / "circles.json").write_text(json.dumps(twice))  # said as it is, not wrapped in
    with pytest.raises(calibrate.TacMAEError, match=r"circles.json: names press_0.png twice$"):
        calibrate.read_folder(src)  # "needs {file: [x, y, r]} ... (TacMAEError: ...)"


@pytest.mark.parametrize(
    "form", ["0/1", "0/255 red RGBA", "painted alpha", "16-bit", "opaque but one pixel"]
)
def test_mask_labels_in_the_forms_tools_write(folder, tmp_path, form):
    """A mask means the same as 0/1, 0/255 grey, a colour on black or the opaque part of an
    RGBA image, at 8 or 16 bits; an empty mask is an error naming it."""
    import cv2

    r = synth.Renderer(SynthConfig(calibration="gelsight", render_hw=(120, 160), render_batch=6))
    src = indenters.write_calibration_folder(tmp_path / "m", r, n=6, seed=3, masks=True)
    _, _, want = calibrate.read_folder(src)
    files = sorted(src.glob("*_mask.png"))
    for f in files:
        m = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) > 127
        if form == "0/1":
            out = m.astype(np.uint8)
        elif form == "0/255 red RGBA":  # red paint on opaque black: grey 76, not above 127
            out = np.zeros((*m.shape, 4), np.uint8)
            out[..., 3] = 255
            out[m, 2] = 255
        elif form == "painted alpha":  # white everywhere, the contact opaque
            out = np.full((*m.shape, 4), 255, np.uint8)
            out[..., 3] = np.where(m, 255, 0)
        elif form == "16-bit":
            out = m.astype(np.uint16) * 65535
        else:  # a white disk on opaque black, one pixel of the canvas not quite opaque
            out = np.zeros((*m.shape, 4), np.uint8)
            out[m] = 255
            out[..., 3] = 255
            out[0, 0, 3] = 254
        cv2.imwrite(str(f), out)
    _, _, got = calibrate.read_folder(src)
    assert all(np.array_equal(a, b) for a, b in zip(got, want, strict=True))
    cv2.imwrite(str(files[0]), np.zeros(want[0].shape, np.uint8))
    with pytest.raises(calibrate.TacMAEError, match=f"{files[0].name}: marks no contact"):
        calibrate.read_folder(src)


@pytest.mark.parametrize("case", ["cut", "size", "everywhere"])
def test_a_bad_mask_label_is_a_one_line_error(tmp_path, capfd, case):
    """A mask cut short (OpenCV logged its own "[ERROR] ..." line beside the error), one of
    another size (said with both sizes), or one marking every pixel (taken: a label of the
    whole frame, as an empty one is refused): exit 2, one line naming the mask, no file."""
    import cv2

    r = synth.Renderer(SynthConfig(calibration="gelsight", render_hw=(120, 160), render_batch=6))
    src = indenters.write_calibration_folder(tmp_path / "m", r, n=2, seed=3, masks=True)
    mask = src / "press_0_mask.png"
    if case == "cut":
        mask.write_bytes(mask.read_bytes()[:20])
        word = "press_0_mask.png: truncated or not a PNG file"
    elif case == "size":
        big = np.zeros((240, 320), np.uint8)
        big[100:140, 100:140] = 255
        cv2.imwrite(str(mask), big)
        word = "press_0_mask.png: 320x240, its frame press_0.png 160x120"
    else:
        cv2.imwrite(str(mask), np.full((120, 160), 255, np.uint8))
        word = "press_0_mask.png: marks every pixel as contact"
    capfd.readouterr()
    out = tmp_path / "c.json"
    assert main(["calibrate-contact", "--src", str(src), "--out", str(out), "--folds", "0"]) == 2
    err = capfd.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and word in err, err
    assert not out.exists()


def test_a_fit_that_finds_no_labelled_contact_writes_nothing(folder, tmp_path, capsys):
    """Labels that mark where no frame shows a contact (here: every circle moved to a corner)
    leave the best IoU near 0: exit 2, no calibration written."""
    import shutil

    src = tmp_path / "src"
    shutil.copytree(folder, src)
    lines = (src / "circles.csv").read_text().splitlines()
    lines = lines[:1] + [f"{ln.split(',')[0]},12,12,8" for ln in lines[1:]]
    (src / "circles.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "c.json"
    assert main(["calibrate-contact", "--src", str(src), "--out", str(out), "--folds", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "finds no contact they mark" in err, err
    assert not out.exists()


def test_calibration_narrows_the_work_width_for_frames_cropped_to_part_of_the_gel():
    """Real Mini presses cut to 260 x 260 px around the ball (a zoomed camera): the contact is
    larger in the detector's pixels than its settings expect; the width stage picks a narrower
    work width, and the presses the fit did not see gain over the same search without it."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import contact_crops

    from tacmae_jax.data import real_presses

    p = real_presses.load("gelsight_mini")
    win = contact_crops.window(p, 260)
    truth = p.masks()
    frames, masks, ref = [f[win] for f in p.frames], [m[win] for m in truth], p.reference[win]
    even, odd = list(range(0, len(p), 2)), list(range(1, len(p), 2))
    small = {"threshold": (1.8,), "smooth_peak": (8.0,), "tex_rel": (0.1,)}
    ious = {}
    for scales in (None, ()):
        cfg, _, _ = calibrate.fit(
            [frames[i] for i in even], ref, [masks[i] for i in even], grid=small, edge_grid={},
            channel_grid=(), balance=False, width_scales=scales,
        )  # fmt: skip
        ious[scales] = contact_crops.mean_iou(cfg, frames, ref, masks, odd)
        if scales is None:
            assert cfg.work_width < ContactConfig().work_width
    assert ious[None] > ious[()] + 0.03, ious


@pytest.mark.parametrize(
    "doc, word",
    [
        (None, "calibration file does not exist"),
        ({"contact": {"threshold": "high"}}, "data.contact.threshold: expected float"),
        # values of the right type out of range: named with the file (they were named
        # without it, or, a NaN, taken, changing every mask)
        ({"contact": {"threshold": float("nan")}}, "data.contact.threshold must be a finite"),
        ({"contact": {"work_width": -5}}, "data.contact.work_width must be a finite number in"),
        ({"contact": {"floor_quantile": 2}}, "data.contact.floor_quantile must be a finite"),
        ({"contact": {"slope_balance": [1, 2, 3]}}, "data.contact.slope_balance: empty (none)"),
        # a matrix that erases a colour direction (all zeros: every mask empty) was taken
        ({"contact": {"slope_balance": [0] * 9}}, "data.contact.slope_balance: a singular"),
        # nine values, one a NaN: said as the values (was: "got 9 values", of nine asked for)
        ({"contact": {"slope_balance": [1] * 8 + [float("nan")]}}, "got (1.0, 1.0, 1.0, 1.0, "),
        ({"contact": {"slope_balance": [1, 0, 0, 0, 1, 0, 1, 0, 0]}}, "a singular matrix"),
        # a hand edit's extra digits: a traceback of OpenCV's out-of-memory error, or minutes
        ({"contact": {"erode": 50000}}, "data.contact.erode must be a finite number in [0, 256]"),
        ({"contact": {"close_radius": 1024}}, "close_radius must be a finite number in [0, 256]"),
        ({"contact": {"work_width": 10**6}}, "work_width must be a finite number in [16, 4096]"),
    ],
)
def test_a_missing_or_bad_calibration_file_is_named(folder, tmp_path, capsys, doc, word):
    path = tmp_path / "c.json"
    if doc is not None:
        path.write_text(json.dumps(doc))
    args = ["prepare", "--src", str(folder), "--out", str(tmp_path / "ds"), "--contact", str(path)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{path}: " in err and word in err, err


def test_a_hand_edited_calibration_file_is_read_as_written(tmp_path):
    """A file saved by a Windows editor (a BOM first) reads as the file it was: it was "not a
    calibration file"; a key named twice (an edit added above the old one) is an error naming
    it: the last one was taken without a word, the edit ignored."""
    text = (calibrate.PRESETS_DIR / "gelsight.json").read_text()
    path = tmp_path / "c.json"
    path.write_text("\ufeff" + text, encoding="utf-8")
    assert calibrate.load_contact(path) == calibrate.load_contact("gelsight")
    path.write_text(text.replace('"threshold"', '"threshold": 9.0, "threshold"', 1))
    with pytest.raises(calibrate.TacMAEError, match=f"{path}: names threshold twice"):
        calibrate.load_contact(path)


def test_one_labelled_press_says_it_cannot_be_cross_validated(folder, tmp_path, capsys):
    import shutil

    src = tmp_path / "src"
    shutil.copytree(folder, src)
    lines = (src / "circles.csv").read_text().splitlines()
    (src / "circles.csv").write_text("\n".join(lines[:2]) + "\n")
    for f in src.glob("press_*.png"):
        if f.name != lines[1].split(",")[0]:
            f.unlink()
    out = tmp_path / "c.json"
    assert main(["calibrate-contact", "--src", str(src), "--out", str(out)]) == 0
    assert "too few to cross-validate" in capsys.readouterr().err and out.exists()


def test_ball_presses_leave_the_texture_share_alone_unless_told(folder, monkeypatch, tmp_path):
    # A ball's only texture is the ring its edge lights: its labels cannot inform the
    # texture's share of a fabric's peak, so only `textured` labels search TEXTURE_GRID.
    monkeypatch.setattr(calibrate, "GRID", GRID)  # the small grid, with or without tex_rel
    frames, ref, masks = calibrate.read_folder(folder)
    base = ContactConfig(tex_rel=0.17)  # off TEXTURE_GRID, so a searched value shows
    kw = {"edge_grid": {}, "channel_grid": (), "balance": False, "width_scales": ()}
    plain, _, _ = calibrate.fit(frames, ref, masks, base, **kw)
    assert plain.tex_rel == 0.17
    textured, _, _ = calibrate.fit(frames, ref, masks, base, textured=True, **kw)
    assert textured.tex_rel in calibrate.TEXTURE_GRID["tex_rel"]
    # the command: --textured reaches the search and the file says which it was
    for flag, want in (["--textured"], True), ([], False):
        out = tmp_path / f"c{want}.json"
        args = ["calibrate-contact", "--src", str(folder), "--out", str(out), "--folds", "0"]
        # at half the peak a ring's inside is lost, so a search that looks moves off it
        assert main([*args, *flag, "--set", "data.contact.tex_rel=0.5"]) == 0
        doc = json.loads(out.read_text())
        assert doc["textured"] is want
        assert (doc["contact"]["tex_rel"] == 0.5) is not want, doc["contact"]["tex_rel"]


@pytest.mark.parametrize("name", calibrate.PRESETS)
def test_shipped_presets_are_held_out_calibrations_of_real_presses(name):
    # `bench/contact_presets.py --check` refits them (minutes); here: what each file claims
    path = calibrate.calibration_file(name)
    assert path == calibrate.PRESETS_DIR / f"{name}.json" and path.is_file()
    doc = json.loads(path.read_text())
    assert doc["textured"] is False and "real ball presses" in doc["src"]
    held = doc["held_out"]
    assert held["folds"] == 5 and held["verdict"] == "holds" and held["difference_ci"][0] > 0
    cfg = calibrate.load_contact(name)
    assert json.loads(json.dumps(dataclasses.asdict(cfg))) == doc["contact"]
    assert cfg != ContactConfig() and cfg.tex_rel == ContactConfig().tex_rel


def test_a_preset_name_stands_for_its_file_in_prepare(folder, tmp_path, capsys):
    import shutil

    src = tmp_path / "src"  # the presses as loose frames of two classes, one reference
    for i in range(6):
        (src / "ab"[i // 3]).mkdir(parents=True, exist_ok=True)
        shutil.copy(folder / f"press_{i}.png", src / "ab"[i // 3] / f"press_{i}.png")
    shutil.copy(folder / "reference.png", src / "reference.png")
    out = tmp_path / "ds"
    select = ["partial_min=0.01", "partial_max=0.03", "adequate_min=0.045"]  # small balls
    args = ["prepare", "--src", str(src), "--out", str(out), "--contact", "gelsight_mini"]
    args += [a for v in select for a in ("--set", f"data.select.{v}")]
    assert main(args) == 0
    from tacmae_jax import data

    recorded = data.load_dataset(out).preprocessing["contact"]
    from tacmae_jax.config import build_group

    want = calibrate.load_contact("gelsight_mini")
    assert build_group(ContactConfig, recorded, "data.contact") == want != ContactConfig()
    capsys.readouterr()
    args[args.index("gelsight_mini")] = "gelsight_max"  # neither a file nor a preset
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [
        "tacmae prepare: error: gelsight_max: calibration file does not exist, and it is not a "
        "preset (gelsight, gelsight_mini)"
    ], err


def test_the_shipped_mini_preset_is_what_its_bench_fits(bench_script, tmp_path, capsys):
    """About 15 s: `bench/contact_presets.py --check` refits the preset from taxim's real
    presses and compares it with the shipped file, writing nothing into the package."""
    shipped = calibrate.PRESETS_DIR / "gelsight_mini.json"
    before = shipped.read_bytes()
    out = tmp_path / "presets.json"
    assert bench_script("contact_presets").main(
        ["--check", "--sensors", "gelsight_mini", "--out", str(out)]
    ) == 0
    (row,) = json.loads(out.read_text())
    assert row["shipped_matches"] and row["verdict"] == "holds"
    assert shipped.read_bytes() == before
