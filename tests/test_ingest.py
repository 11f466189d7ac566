"""Real-data ingest: the four layouts on small files written here, and every kind of bad
input as a one-line error with exit code 2 and no output folder left behind."""

import csv
import dataclasses
import json
import shutil

import cv2
import numpy as np
import pytest

from tacmae_jax import data
from tacmae_jax.cli import main
from tacmae_jax.data import contact, ingest
from tacmae_jax.errors import TacMAEError

HW = (96, 128)


def _press(n=8, seed=0):
    """A fake GelSight press: reference + `n` frames whose textured square grows to the field."""
    h, w = HW
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    ref = np.stack([110 + 40 * xx / w, 120 + 20 * yy / h, 150 - 30 * xx / w], -1)
    ref[((xx % 10 - 5) ** 2 + (yy % 10 - 5) ** 2) < 4] *= 0.3
    rng = np.random.default_rng(seed)
    tex = cv2.resize(
        rng.uniform(-40, 40, (h // 3, w // 3, 3)), (w, h), interpolation=cv2.INTER_NEAREST
    )
    frames = []
    for k in range(1, n + 1):
        side = np.sqrt(k / n)
        m = (np.abs(yy - h / 2) < side * h / 2) & (np.abs(xx - w / 2) < side * w / 2)
        f = ref.copy()
        f[m] += tex[m]
        frames.append(np.clip(f, 0, 255).astype(np.uint8))
    return np.clip(ref, 0, 255).astype(np.uint8), frames


def _imwrite(path, rgb):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _video(path, frames, fourcc):
    path.parent.mkdir(parents=True, exist_ok=True)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10, (HW[1], HW[0]))
    for f in frames:
        w.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    w.release()


def _folders(src, classes=("cotton", "denim"), events=3):
    for c, cls in enumerate(classes):
        for e in range(events):
            ref, frames = _press(seed=10 * c + e)
            ev = src / cls / f"press{e}"
            if e == 0:  # explicit reference, frames named out of lexical order
                _imwrite(ev / "reference.png", ref)
                for k, f in enumerate(frames):
                    _imwrite(ev / f"frame{k + 1}.jpg", f)
            else:  # the first frame in name order is the reference
                for k, f in enumerate([ref, *frames]):
                    _imwrite(ev / f"{k:03d}.png", f)
    return src


def _prepare(src, out, *extra):
    return main(
        [
            "prepare",
            "--src",
            str(src),
            "--out",
            str(out),
            "--quiet",
            "--set",
            "data.image_size=[32,32]",
            *extra,
        ]
    )


def test_folder_layout(tmp_path, tiny_cfg):
    src = _folders(tmp_path / "src")
    out = data.prepare(tiny_cfg, src, tmp_path / "ds", progress=False)
    ds = data.load_dataset(out)
    assert ds.class_names == ["cotton", "denim"] and ds.image_shape == (32, 32, 3)
    assert set(ds.placements) == {""}
    assert len(ds.select(role="adequate")) > 0 and len(ds.select(role="partial")) > 0
    events = set(ds.event_ids)
    assert len(events) == 6 and "cotton__press0" in events
    # the detection that chose the frames is stored with them, at the stored size
    assert ds.has_contact_masks and ds.contact_masks().shape == (len(ds), 32, 32)
    assert np.abs(ds.contact_masks().mean(axis=(1, 2)) - ds.contact_fractions).max() < 0.05
    info = json.loads((out / "dataset.json").read_text())
    assert info["source"] == "prepare" and info["skipped"] == []
    # contact grows with the square: fractions follow frame order within an event
    rows = [
        r for r in csv.DictReader((out / "manifest.csv").open()) if r["event_id"] == "denim__press1"
    ]
    fr = [float(r["contact_fraction"]) for r in sorted(rows, key=lambda r: int(r["frame_index"]))]
    assert fr == sorted(fr) and rows[0]["true_fraction"] == ""
    with pytest.raises(TacMAEError, match="no true contact masks"):
        ds.true_masks()


def test_natural_frame_order_and_explicit_reference(tmp_path, tiny_cfg):
    ref, frames = _press()
    ev = tmp_path / "src" / "a" / "e"
    _imwrite(ev / "reference.png", ref)
    for k, f in enumerate(frames):  # frame10 must come after frame9
        _imwrite(ev / f"frame{k + 3}.png", f)
    events = ingest.scan(tmp_path / "src")
    loaded_ref, loaded, idx = events[0].load()
    assert np.array_equal(loaded_ref, ref) and len(loaded) == len(frames) and idx == list(range(8))
    assert all(np.array_equal(a, b) for a, b in zip(loaded, frames, strict=True))


def test_one_reference_per_sensor_is_shared_by_its_presses(tmp_path, capsys):
    # SRC/<sensor>/reference.png beside the press folders (one no-contact frame per sensor):
    # every frame of a press is a frame, none is taken as its reference
    src = tmp_path / "src"
    ref, frames = _press()
    for cls in ("mini", "domed"):
        _imwrite(src / cls / "reference.png", ref)
        for e in range(2):
            for k, f in enumerate(frames):
                _imwrite(src / cls / f"press{e}" / f"{k}.png", f)
    _video(src / "mini" / "take.avi", frames, "MJPG")  # a video of the same sensor
    events = ingest.scan(src)
    assert [ev.reference for ev in events] == ["class"] * 5
    for ev in events:
        loaded_ref, loaded, idx = ev.load()
        assert np.array_equal(loaded_ref, ref) and len(loaded) == len(frames), ev.name
        assert idx == list(range(len(frames)))
    # the first frame (a press already touching) is not the reference: it is kept as a frame
    assert np.array_equal(events[0].load()[1][0], frames[0])
    assert _prepare(src, tmp_path / "ds") == 0
    out = capsys.readouterr().out
    assert "no-contact reference: 5 their class folder's" in out, out
    info = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert info["references"] == {
        "event": 0,
        "group": 0,
        "class": 5,
        "source": 0,
        "first frame": 0,
    }


def test_events_grouped_in_folders_below_their_class(tmp_path, capsys):
    # SRC/<class>/<session>/<event>/...: a session folder holds events, not frames, and its
    # reference (one no-contact frame per session) is the nearest for the events below it
    src = tmp_path / "src"
    ref, frames = _press()
    other_ref = np.clip(ref.astype(int) + 9, 0, 255).astype(np.uint8)
    _imwrite(src / "reference.png", other_ref)
    for cls in ("cotton", "denim"):
        _imwrite(src / cls / "day1" / "reference.png", ref)
        for e in range(2):
            for k, f in enumerate(frames):
                _imwrite(src / cls / "day1" / f"press{e}" / f"{k}.png", f)
        _video(src / cls / "day2" / "robot" / "take.avi", [ref, *frames], "MJPG")
    events = ingest.scan(src)
    names = [(ev.class_name, ev.name, ev.reference) for ev in events]
    assert names[:3] == [
        ("cotton", "day1/press0", "group"),
        ("cotton", "day1/press1", "group"),
        ("cotton", "day2/robot/take", "source"),
    ]
    for ev in events:
        loaded_ref, loaded, _ = ev.load()
        want = ref if ev.reference == "group" else other_ref
        assert np.array_equal(loaded_ref, want) and len(loaded) == len(frames) + (
            ev.reference == "source"
        )
    assert _prepare(src, tmp_path / "ds") == 0
    assert "4 their group folder's, 2 the source folder's" in capsys.readouterr().out
    ids = set(data.load_dataset(tmp_path / "ds").event_ids)
    assert {"cotton__day1_press0", "denim__day2_robot_take"} <= ids


def test_loose_frames_in_class_folders(tmp_path, capsys, tiny_cfg):
    """SRC/<class>/<frame>.png beside one reference (an image-classification layout): each
    frame an event of its own, all measured on their class folder's noise floor, so that the
    frames of a press detect what they detect as the press's folder."""
    ref, frames = _press(seed=4)
    for cls in ("cotton", "denim"):  # cotton's reference in its folder, denim's the source's
        _imwrite(tmp_path / "loose" / (cls if cls == "cotton" else "") / "reference.png", ref)
        _imwrite(tmp_path / "press" / cls / "p" / "reference.png", ref)
        for k, f in enumerate(frames):
            _imwrite(tmp_path / "loose" / cls / f"touch{k}.png", f)
            _imwrite(tmp_path / "press" / cls / "p" / f"{k}.png", f)
    events = ingest.scan(tmp_path / "loose")
    assert len(events) == 2 * len(frames) and events[1].name == "touch1"
    assert [ev.reference for ev in events] == ["class"] * 8 + ["source"] * 8
    assert {ev.floor_group for ev in events[:8]} == {str(tmp_path / "loose" / "cotton")}
    loaded_ref, loaded, idx = events[3].load()
    assert np.array_equal(loaded_ref, ref) and np.array_equal(loaded[0], frames[3]) and idx == [0]
    assert _prepare(tmp_path / "loose", tmp_path / "ds") == 0
    assert "16 loose frames (single frames, not in a press's folder)" in capsys.readouterr().out
    assert _prepare(tmp_path / "press", tmp_path / "ds_press") == 0

    def fractions(out):
        rows = csv.DictReader((out / "manifest.csv").open())
        return sorted((r["class_name"], float(r["contact_fraction"])) for r in rows)

    assert fractions(tmp_path / "ds") == fractions(tmp_path / "ds_press")
    ds = data.load_dataset(tmp_path / "ds")
    assert "denim__touch7" in ds.event_ids and len(set(ds.event_ids)) == len(ds)
    assert json.loads((tmp_path / "ds" / "dataset.json").read_text())["loose_frames"] == 16
    # the reason for the shared floor: a frame in full contact has no untouched field, and
    # on a floor of its own it detects nothing
    alone = contact.event_fractions([frames[-1]], ref, tiny_cfg.data.contact)[0]
    assert alone < 0.1 < 0.9 < contact.event_fractions(frames, ref, tiny_cfg.data.contact)[-1]


def test_to_8bit_scales_a_press_by_its_sensor_depth():
    rng = np.random.default_rng(0)
    twelve = [rng.integers(0, 4096, (4, 5, 3)).astype(np.uint16) for _ in range(3)]
    twelve[1][0, 0, 0] = 4095
    out, depth = ingest.to_8bit(twelve, "p")
    assert depth == 12 and all(o.dtype == np.uint8 for o in out)
    for o, i in zip(out, twelve, strict=True):  # one shift for the whole press: // 2**(12-8)
        np.testing.assert_array_equal(o, (i.astype(np.int64) // 16).astype(np.uint8))
    dim = [(i // 4).astype(np.uint16) for i in twelve]  # a dim 12-bit press (max 1023): 10-bit
    assert ingest.to_8bit(dim, "p")[1] == 10
    full = [np.full((2, 2, 3), 65535, np.uint16)]
    assert ingest.to_8bit(full, "p")[0][0].max() == 255 and ingest.to_8bit(full, "p")[1] == 16
    eight = [np.zeros((2, 2, 3), np.uint8)]
    assert ingest.to_8bit(eight, "p") == (eight, 8)
    with pytest.raises(TacMAEError, match="p: the press mixes 8-bit and 16-bit"):
        ingest.to_8bit([eight[0], full[0]], "p")


def test_16_bit_recordings_give_the_8_bit_data_set(tmp_path, capsys):
    """A 12-bit camera's PNGs (values 0-4095 in 16-bit files) store what its 8-bit frames
    store: the frames and their detected contact, file for file."""
    rng = np.random.default_rng(3)
    for depth, folder in ((8, "src8"), (12, "src12")):
        for c, cls in enumerate(("cotton", "denim")):
            for e in range(2):
                ref, frames = _press(seed=10 * c + e)
                for k, f in enumerate([ref, *frames]):
                    img = f
                    if depth == 12:  # the same image, with the 4 bits below it filled
                        img = (f.astype(np.uint16) << 4) + rng.integers(0, 16, f.shape, np.uint16)
                    name = "reference.png" if k == 0 else f"{k}.png"
                    _imwrite(tmp_path / folder / cls / f"press{e}" / name, img)
    assert cv2.imread(str(tmp_path / "src12/cotton/press0/1.png"), -1).dtype == np.uint16
    assert _prepare(tmp_path / "src8", tmp_path / "ds8") == 0
    assert "16-bit" not in capsys.readouterr().out
    assert _prepare(tmp_path / "src12", tmp_path / "ds12") == 0
    assert "16-bit images, scaled to 8 bits by one shift for the source: 4 as 12-bit data" in (
        capsys.readouterr().out
    )
    a, b = tmp_path / "ds8", tmp_path / "ds12"
    assert (a / "manifest.csv").read_text() == (b / "manifest.csv").read_text()
    for png in sorted(a.rglob("*.png")):
        assert png.read_bytes() == (b / png.relative_to(a)).read_bytes(), png
    assert json.loads((b / "dataset.json").read_text())["bit_depths"] == {"12": 4}


def test_one_bit_depth_for_the_whole_source(tmp_path, capsys, tiny_cfg):
    """A 12-bit camera's dim press (every value under 1024) is scaled as its bright presses
    are (by 4 bits), not as 10-bit data: its frames keep the scale the model is trained on.
    `data.bit_depth` states the depth; a value beyond it is a one-line error."""
    ref, frames = _press(seed=2)
    bright = [f.astype(np.uint16) << 4 for f in (ref, *frames)]  # 12-bit values
    dim = [f.astype(np.uint16) << 2 for f in (ref, *frames)]  # the same scene, 4x darker
    for name, images in (("bright", bright), ("dim", dim)):
        for k, img in enumerate(images):
            _imwrite(tmp_path / "src" / "cotton" / name / f"{k}.png", img)
    events = ingest.scan(tmp_path / "src")
    assert ingest.source_depth(events, tiny_cfg) == 12
    assert ingest.to_8bit(dim, "p")[1] == 10  # alone, the dim press would read as 10-bit
    _, loaded, _ = ingest._load_field(events[1], tiny_cfg, 12)[:3]
    assert all(f.max() <= 63 for f in loaded)  # 12-bit data: 4 bits shifted out, as bright's
    assert _prepare(tmp_path / "src", tmp_path / "ds") == 0
    assert "2 as 12-bit data" in capsys.readouterr().out
    sixteen = dataclasses.replace(tiny_cfg, data=dataclasses.replace(tiny_cfg.data, bit_depth=16))
    assert all(f.max() <= 15 for f in ingest._load_field(events[0], sixteen, 16)[1])
    assert ingest.source_depth(events, sixteen) == 16
    rc = _prepare(tmp_path / "src", tmp_path / "ds10", "--set", "data.bit_depth=10")
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    peak = max(int(im.max()) for im in bright)
    assert f"bright: holds the value {peak}, beyond 10-bit data (data.bit_depth)" in err, err
    assert not (tmp_path / "ds10").exists()
    assert _prepare(tmp_path / "src", tmp_path / "ds11", "--set", "data.bit_depth=11") == 2
    assert "data.bit_depth must be 0 (auto), 10, 12, 14 or 16, got 11" in capsys.readouterr().err


def test_reference_nearest_the_event_wins(tmp_path):
    src = tmp_path / "src"
    ref, frames = _press()
    own = np.clip(ref.astype(int) + 3, 0, 255).astype(np.uint8)
    _imwrite(src / "background.png", ref)  # the whole source's
    for name in ("a", "b"):
        for k, f in enumerate(frames):
            _imwrite(src / "cotton" / name / f"{k}.png", f)
    _imwrite(src / "cotton" / "a" / "ref.png", own)
    events = ingest.scan(src)
    assert [ev.reference for ev in events] == ["event", "source"]
    assert np.array_equal(events[0].load()[0], own)
    assert np.array_equal(events[1].load()[0], ref)


def test_two_references_in_one_folder_is_an_error(tmp_path, capsys):
    src = _folders(tmp_path / "src", events=2)
    ref = _press()[0]
    _imwrite(src / "cotton" / "reference.png", ref)
    _imwrite(src / "cotton" / "reference.jpg", ref)
    err = _assert_failed(tmp_path, capsys, _prepare(src, tmp_path / "ds"), "cotton")
    assert "more than one reference image (reference.jpg, reference.png)" in err


def test_shared_reference_of_another_size_names_both_files(tmp_path, capsys):
    src = _folders(tmp_path / "src", events=2)
    ref = _press()[0]
    _imwrite(src / "denim" / "reference.png", cv2.resize(ref, (64, 48)))
    err = _assert_failed(tmp_path, capsys, _prepare(src, tmp_path / "ds"), "reference.png")
    assert "differ in size" in err


def test_video_layout(tmp_path):
    src = tmp_path / "src"
    for c, cls in enumerate(("silk", "wool")):
        for e, (ext, cc) in enumerate((("avi", "MJPG"), ("mp4", "mp4v"), ("mkv", "XVID"))):
            ref, frames = _press(seed=c * 2 + e)
            _video(src / cls / f"take{e}.{ext}", [ref, *frames], cc)
    assert _prepare(src, tmp_path / "ds") == 0
    ds = data.load_dataset(tmp_path / "ds")
    assert ds.class_names == ["silk", "wool"] and len(set(ds.event_ids)) == 6
    assert len(ds.select(role="adequate")) > 0


def test_a_video_short_of_its_estimated_frame_count_is_whole(tmp_path, monkeypatch):
    """A variable-rate recording's stated count is duration x mean rate, an estimate that can
    overshoot by a frame or two; a video cut short loses far more and stays an error."""
    ref, frames = _press(n=40)
    _video(tmp_path / "take.avi", [ref, *frames], "MJPG")
    real = cv2.VideoCapture

    class Overstated:  # a container that states more frames than it holds
        def __init__(self, path, extra):
            self.cap, self.extra = real(path), extra

        def get(self, prop):
            v = self.cap.get(prop)
            return v + self.extra if prop == cv2.CAP_PROP_FRAME_COUNT else v

        def __getattr__(self, name):
            return getattr(self.cap, name)

    for extra, whole in ((0, True), (2, True), (3, False), (20, False)):
        monkeypatch.setattr(ingest.cv2, "VideoCapture", lambda p, e=extra: Overstated(p, e))
        if whole:
            assert len(ingest.read_video(tmp_path / "take.avi")) == 41
        else:
            with pytest.raises(TacMAEError, match="truncated video"):
                ingest.read_video(tmp_path / "take.avi")


@pytest.mark.parametrize("ext, kind", [(".png", "PNG"), (".jpg", "JPEG")])
def test_an_image_named_as_a_video_is_a_one_line_error(tmp_path, capsys, ext, kind):
    # Found by a user trial: a frame saved under a video's name (take.mp4 holding a JPEG) was
    # read by FFmpeg as a video of one frame and stored as a press without a word.
    src = _folders(tmp_path / "src", events=2)
    ref, frames = _press(seed=5)
    _imwrite(src / "denim" / "reference.png", ref)
    ok, buf = cv2.imencode(ext, cv2.cvtColor(frames[-1], cv2.COLOR_RGB2BGR))
    (src / "denim" / "take.mp4").write_bytes(buf.tobytes())
    err = _assert_failed(tmp_path, capsys, _prepare(src, tmp_path / "ds"), "take.mp4")
    assert f"is a {kind} image, not a video" in err, err


@pytest.mark.parametrize("name", ["reference.avi", "bg.npy"])
def test_a_video_or_array_named_as_a_reference_is_a_one_line_error(tmp_path, capsys, name):
    # Found by a user trial: a no-contact recording saved as cotton/reference.avi was read as a
    # press named 'reference' (its frames stored, the class's presses on their first frames),
    # and a reference.npy of one image was refused with advice that led to another error.
    src = _folders(tmp_path / "src", events=2)
    ref, _ = _press(seed=5)
    path = src / "cotton" / name
    if name.endswith(".avi"):
        _video(path, [ref] * 4, "MJPG")
    else:
        np.save(path, ref[None])
    err = _assert_failed(tmp_path, capsys, _prepare(src, tmp_path / "ds"), name)
    assert "named as a no-contact reference: a reference is an image" in err, err


@pytest.mark.parametrize("name", ["take.avi", "take.npy"])
def test_a_recording_outside_any_class_folder_is_a_one_line_error(tmp_path, capsys, name):
    # Found by a user trial: a video or array file directly in SRC, beside the class folders,
    # was left out without a word.
    src = _folders(tmp_path / "src", events=2)
    ref, frames = _press(seed=5)
    if name.endswith(".avi"):
        _video(src / name, [ref, *frames], "MJPG")
    else:
        np.save(src / name, np.stack(frames))
    err = _assert_failed(tmp_path, capsys, _prepare(src, tmp_path / "ds"), name)
    assert "directly in the source folder, outside any class folder" in err, err


def test_an_image_outside_any_class_folder_is_left_out_with_a_note(tmp_path, capsys):
    # A picture of the set-up, or a --preview written into SRC, beside the class folders: the
    # data set is the class folders', and a note names what was left out (before: no word).
    src = _folders(tmp_path / "src", events=2)
    main(["prepare", "--src", str(src), "--out", str(tmp_path / "plain")])
    capsys.readouterr()
    ref, frames = _press(seed=5)
    _imwrite(src / "setup.png", frames[-1])
    main(["prepare", "--src", str(src), "--out", str(tmp_path / "ds")])
    err = capsys.readouterr().err
    assert "1 image(s) directly in the source folder" in err and "setup.png" in err, err
    plain = (tmp_path / "plain" / "manifest.csv").read_text()
    assert (tmp_path / "ds" / "manifest.csv").read_text() == plain


def test_array_file_layout(tmp_path, capsys):
    """Presses stored as NumPy arrays: an .npy of frames beside the class folder's reference,
    an .npz holding its own reference (taxim's data packs: `imgs` and `f0`), a grayscale
    uint16 .npz; they detect what the same presses detect as folders of PNGs."""
    src, png = tmp_path / "src", tmp_path / "png"
    ref, frames = _press(seed=5)
    _imwrite(src / "cotton" / "reference.png", ref)
    (src / "denim").mkdir()
    np.save(src / "cotton" / "take.npy", np.stack(frames))
    np.savez(src / "denim" / "pack.npz", imgs=np.stack(frames), f0=ref)
    for cls, name in (("cotton", "take"), ("denim", "pack")):
        _imwrite(png / cls / name / "reference.png", ref)
        for k, f in enumerate(frames):
            _imwrite(png / cls / name / f"{k}.png", f)
    events = ingest.scan(src)
    assert [(ev.name, ev.reference) for ev in events] == [("take", "class"), ("pack", "event")]
    for ev in events:
        loaded_ref, loaded, idx = ev.load()
        assert np.array_equal(loaded_ref, ref) and idx == list(range(len(frames)))
        assert all(np.array_equal(a, b) for a, b in zip(loaded, frames, strict=True))
    assert _prepare(src, tmp_path / "ds") == 0
    assert _prepare(png, tmp_path / "ds_png") == 0
    a, b = (tmp_path / d / "manifest.csv" for d in ("ds", "ds_png"))
    assert a.read_text() == b.read_text()
    # grayscale, 16-bit, the frames under their own name beside other arrays
    gray = np.stack([f[..., 1].astype(np.uint16) << 4 for f in frames])
    np.savez(tmp_path / "g.npz", frames=gray, reference=ref[..., 1].astype(np.uint16) << 4, t=[0])
    loaded, own = ingest.read_array(tmp_path / "g.npz")
    assert own.shape == (*HW, 3) and own.dtype == np.uint16 and len(loaded) == len(frames)
    assert np.array_equal(loaded[2][..., 0], gray[2]) and np.array_equal(loaded[2][..., 2], gray[2])


@pytest.mark.parametrize(
    "case, message",
    [
        ("truncated", "cannot be read as a NumPy array file"),
        ("pickled", "cannot be read as a NumPy array file"),
        ("text", "take.npz: is not a .npz archive"),  # NumPy calls it pickled data
        ("float", "float32 frames; expected uint8 or uint16"),
        ("unnamed", "holds arrays ['a', 'b']; name the frames one of"),
        ("shape", "frames of shape (8, 96)"),
        ("reference", "differ in size"),
        # found by a user trial: frames of no pixels failed in the detector with a message for
        # its API's callers; two arrays named as frames (or references) read the first in the
        # list of names, the other left out without a word
        ("empty", "frames of shape (8, 0, 0, 3)"),
        ("two_frames", "holds frames under 2 names ['frames', 'images']; keep one"),
        ("two_refs", "holds a reference under 2 names ['ref', 'bg']; keep one"),
        # ... and signed or boolean frames were told 'not floats'
        ("int16", "int16 frames; expected uint8 or uint16 pixels (a camera's values, convert"),
    ],
)
def test_bad_array_files_are_one_line_errors(tmp_path, capsys, case, message):
    src = tmp_path / "src"
    ref, frames = _press()
    stack = np.stack(frames)
    npy = ("pickled", "float", "shape", "empty", "int16")
    path = src / "cotton" / ("take.npy" if case in npy else "take.npz")
    path.parent.mkdir(parents=True)
    if case == "truncated":
        np.savez_compressed(path, frames=stack, ref=ref)
        _truncate(path)
    elif case == "pickled":
        np.save(path, np.array([{"frame": 1}], dtype=object), allow_pickle=True)
    elif case == "float":
        np.save(path, stack.astype(np.float32) / 255)
    elif case == "text":
        path.write_text("frames,of,a,spreadsheet\n")
    elif case == "unnamed":
        np.savez(path, a=stack, b=stack)
    elif case == "shape":
        np.save(path, stack[:, :, 0, 0])
    elif case == "empty":
        np.save(path, stack[:, :0, :0])
    elif case == "int16":
        np.save(path, stack.astype(np.int16))
    elif case == "two_frames":
        np.savez(path, frames=stack, images=stack[:2])
    elif case == "two_refs":
        np.savez(path, frames=stack, ref=ref, bg=np.zeros_like(ref))
    else:
        np.savez(path, frames=stack, ref=ref[:48])
    err = _assert_failed(tmp_path, capsys, _prepare(src, tmp_path / "ds"), "take.np")
    assert message in err, err


def test_a_big_endian_array_file_is_read_as_its_values(tmp_path):
    # Found by a user trial: uint16 saved big-endian (`>u2`, as MATLAB or a camera SDK may
    # write it) was refused as '>u2 frames; expected uint8 or uint16 pixels'.
    ref, frames = _press()
    wide = np.stack(frames).astype(np.uint16) << 4
    np.savez(tmp_path / "take.npz", frames=wide.astype(">u2"), ref=(ref.astype(">u2") << 4))
    loaded, own = ingest.read_array(tmp_path / "take.npz")
    assert loaded[0].dtype == np.uint16 and own.dtype == np.uint16
    assert np.array_equal(np.stack(loaded), wide)
    assert np.array_equal(own, ref.astype(np.uint16) << 4)


def test_prepared_recordings_run_the_protocol(tmp_path, capsys, configs_dir):
    """Real recordings, not simulated ones, through the whole protocol: presses as PNG
    folders, NumPy arrays and loose frames, prepared and then trained and evaluated by the
    experiment (TacMAE only, the tiny config) in both input modes, on the stored detected
    contact masks (a prepared data set has no true masks)."""
    src = tmp_path / "src"
    for c, cls in enumerate(("cotton", "denim", "silk", "wool")):
        for e in range(6):
            ref, frames = _press(n=10, seed=100 * c + e)
            if e < 3:
                for k, f in enumerate([ref, *frames]):
                    _imwrite(src / cls / f"press{e}" / f"{k}.png", f)
            elif e < 5:
                (src / cls).mkdir(parents=True, exist_ok=True)
                np.savez(src / cls / f"take{e}.npz", frames=np.stack(frames), reference=ref)
            else:
                _imwrite(src / cls / "reference.png", ref)
                for k, f in enumerate(frames):
                    _imwrite(src / cls / f"touch{k}.png", f)
    assert _prepare(src, tmp_path / "ds") == 0
    work = tmp_path / "run"
    argv = ["experiment", "--config", str(configs_dir / "tiny.py"), "--data",
            str(tmp_path / "ds"), "--workdir", str(work), "--quiet", "--only", "tacmae"]
    assert main(argv) == 0, capsys.readouterr().err
    res = json.loads((work / "results.json").read_text())
    assert res["counts"]["partial/test"] > 0 and res["num_classes"] == 4
    modes = res["rows"]["tacmae"]["modes"]
    for mode in ("all", "contact"):
        for column in ("zero_shot", "probe", "adequate"):
            cell = modes[mode][column]
            assert 0 <= cell["lo"] <= cell["mean"] <= cell["hi"] <= 100, (mode, column, cell)
    assert 0 < modes["contact"]["visible_share"] < 1
    assert json.loads((work / "data.json").read_text())["path"] == str((tmp_path / "ds").absolute())


def test_gelfabric_layout(tmp_path):
    src = tmp_path / "src" / "nested"
    kinds = ["flat", "fold", "rand2"]
    for fabric in (2, 10):
        for d, kind in enumerate(kinds):
            ref, frames = _press(seed=fabric + d)
            for k, f in enumerate([ref, *frames]):
                _imwrite(src / f"F{fabric}_{kind}_{k}_2017-0{d + 1}-01.jpg", f)
    (src / "notes.jpg").write_bytes(b"not part of the data set")  # other names are ignored
    assert _prepare(tmp_path / "src", tmp_path / "ds") == 0
    ds = data.load_dataset(tmp_path / "ds")
    assert ds.class_names == ["F2", "F10"]  # natural order
    assert sorted(set(ds.placements)) == ["flat", "fold", "random"]
    assert len(set(ds.event_ids)) == 6 and "F10_2017-03-01" in ds.event_ids



def test_a_labels_file_names_the_events_and_their_classes(tmp_path, capsys):
    """SRC/<recording>... with a CSV of event,class rows (as many data sets ship): folders,
    videos and single images; the data set is the one class folders of the same presses give."""
    src, folders = tmp_path / "src", tmp_path / "by_class"
    ref, _ = _press()
    rows = ["path,label"]
    for e, cls in enumerate(["denim", "cotton", "denim", "cotton"]):
        for k, f in enumerate(_press(seed=e)[1]):
            _imwrite(src / "day1" / f"take{e}" / f"{k}.png", f)
            _imwrite(folders / cls / f"take{e}" / f"{k}.png", f)
        rows.append(f"day1/take{e},{cls}")
    _imwrite(src / "day1" / "reference.png", ref)  # one no-contact frame for the session
    _imwrite(folders / "reference.png", ref)
    (src / "day1" / "unlabelled").mkdir()  # not named: not read
    labels = tmp_path / "labels.csv"
    labels.write_text("\n".join(rows) + "\n")
    events = ingest.scan(src, labels=labels)
    assert [(ev.class_name, ev.name, ev.reference) for ev in events][:2] == [
        ("denim", "day1/take0", "group"),
        ("cotton", "day1/take1", "group"),
    ]
    assert _prepare(src, tmp_path / "ds", "--labels", str(labels)) == 0
    assert _prepare(folders, tmp_path / "ds_folders") == 0
    a, b = data.load_dataset(tmp_path / "ds"), data.load_dataset(tmp_path / "ds_folders")
    assert a.class_names == b.class_names == ["cotton", "denim"]
    assert sorted(a.contact_fractions) == sorted(b.contact_fractions) and len(a) == len(b)
    assert {e.split("__")[1].removeprefix("day1_") for e in a.event_ids} == {
        e.split("__")[1] for e in b.event_ids
    }
    # no header, a video and one image beside a reference
    _video(src / "robot" / "slide.avi", [ref, *_press(seed=9)[1]], "MJPG")
    _imwrite(src / "touches" / "reference.png", ref)
    _imwrite(src / "touches" / "t1.png", _press(seed=3)[1][-1])
    plain = tmp_path / "plain.csv"
    plain.write_text("robot/slide.avi,silk\ntouches/t1.png,silk\n")
    got = [(ev.class_name, ev.name, ev.reference) for ev in ingest.scan(src, labels=plain)]
    assert got == [("silk", "robot/slide", "first frame"), ("silk", "touches/t1", "group")]
    # names that differ only in case stay two classes, with one line saying so
    rows[1] = rows[1].replace("denim", "Denim")
    labels.write_text("\n".join(rows) + "\n")
    capsys.readouterr()
    assert _prepare(src, tmp_path / "ds_case", "--labels", str(labels)) == 0
    assert data.load_dataset(tmp_path / "ds_case").class_names == ["cotton", "Denim", "denim"]
    notes = [ln for ln in capsys.readouterr().err.splitlines() if "differ only in case" in ln]
    assert len(notes) == 1 and "('Denim', 'denim')" in notes[0], notes


@pytest.mark.parametrize(
    "text, needle",
    [
        ("event,class\nday1/none,denim\n", "labels.csv:2: "),
        ("event,class\n../outside,denim\n", "lies outside"),
        ("event,class\nday1/take0,denim\nday1/take0,silk\n", "labelled again (line 2)"),
        ("folder,colour\nday1/take0,denim\n", "a header needs"),
        ("day1/take0\n", "expected an event and a class"),
        ("", "holds no labels"),
        ("event,class\n", "labels.csv: holds no labels (a header only)"),  # not "src: no ..."
        # zeroed by a crash: a class of NUL bytes was read as a class, one in a path raised
        # ValueError("embedded null byte")
        ("event,class\nday1/take0,den" + "\0" * 8, "labels.csv:2: holds NUL bytes"),
        ("event,class\nday1/ta\0\0ke0,denim\n", "labels.csv:2: holds NUL bytes"),
    ],
)
def test_bad_labels_files_are_one_line_errors(tmp_path, capsys, text, needle):
    src = tmp_path / "src"
    for k, f in enumerate(_press()[1]):
        _imwrite(src / "day1" / "take0" / f"{k}.png", f)
    (tmp_path / "outside").mkdir()
    labels = tmp_path / "labels.csv"
    labels.write_text(text)
    err = _assert_failed(tmp_path, capsys, _prepare(src, tmp_path / "ds", "--labels", str(labels)),
                         needle)
    assert err.startswith("tacmae prepare: error:")


def test_skip_bad_skips_the_labels_rows_it_cannot_use(tmp_path, capsys):
    src = tmp_path / "src"
    for e in range(2):
        for k, f in enumerate(_press(seed=e)[1]):
            _imwrite(src / f"take{e}" / f"{k}.png", f)
    _imwrite(src / "reference.png", _press()[0])
    labels = tmp_path / "labels.csv"
    labels.write_text("event,class\ntake0,denim\ngone,denim\ntake1,silk\n")
    assert _prepare(src, tmp_path / "ds", "--labels", str(labels), "--skip-bad") == 0
    assert "skipped 1 bad input" in capsys.readouterr().out
    info = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert [r["reason"].split(": ")[0] for r in info["skipped"]] == [f"{labels}:3"]
    assert data.load_dataset(tmp_path / "ds").class_names == ["denim", "silk"]


def _system_files(src, resource_fork=b"\x00\x05\x16\x07\x00\x02\x00\x00Mac OS X        "):
    """What copying a source through macOS or Windows leaves in it: a `._name` resource fork
    beside every file, `.DS_Store`, a zip's `__MACOSX/` tree, `Thumbs.db`, `$RECYCLE.BIN`."""
    for p in [p for p in src.rglob("*") if p.is_file()]:
        (p.parent / f"._{p.name}").write_bytes(resource_fork)
        fork = src / "__MACOSX" / p.relative_to(src).parent / f"._{p.name}"
        fork.parent.mkdir(parents=True, exist_ok=True)
        fork.write_bytes(resource_fork)
    for d in [src, *[p for p in src.rglob("*") if p.is_dir()]]:
        (d / ".DS_Store").write_bytes(b"\x00\x00\x00\x01Bud1")
    (src / "$RECYCLE.BIN").mkdir()
    (src / "$RECYCLE.BIN" / "frame.png").write_bytes(b"deleted")
    (src / ".thumbnails" / "x").mkdir(parents=True)
    (src / ".thumbnails" / "x" / "F1_flat_0_2017.jpg").write_bytes(b"a cached preview")


@pytest.mark.parametrize("layout", ["folders", "gelfabric"])
def test_files_an_operating_system_adds_are_not_recordings(tmp_path, layout):
    """A source copied through macOS (resource forks, `__MACOSX`) gives the same data set."""
    clean, copied = tmp_path / "clean", tmp_path / "copied"
    for src in (clean, copied):
        if layout == "folders":
            _folders(src, events=2)
        else:
            for fabric in (1, 2):
                ref, frames = _press(seed=fabric)
                for k, f in enumerate([ref, *frames]):
                    _imwrite(src / f"F{fabric}_flat_{k}_2017-01-01.jpg", f)
    _system_files(copied)
    assert ingest.detect_layout(copied) == layout
    for src in (clean, copied):
        assert _prepare(src, tmp_path / f"ds_{src.name}") == 0
    manifest = [(tmp_path / f"ds_{n}" / "manifest.csv").read_bytes() for n in ("clean", "copied")]
    assert manifest[0] == manifest[1]

# --- bad input ----------------------------------------------------------------------------


def _assert_failed(tmp_path, capsys, rc, name):
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and name in err, err
    assert not (tmp_path / "ds").exists() and not list(tmp_path.glob(".ds.*"))
    return err


def _truncate(path, keep=0.5):
    b = path.read_bytes()
    path.write_bytes(b[: int(len(b) * keep)])


@pytest.mark.parametrize(
    "case",
    [
        "truncated_jpg",
        "truncated_png",
        "garbage_png",
        "truncated_video",
        "sizes",
        "no_reference",
        "loose_without_reference",
        "empty_class",
    ],
)
def test_bad_input_is_a_one_line_error(tmp_path, capsys, case):
    src = _folders(tmp_path / "src", events=2)
    bad = {
        "truncated_jpg": src / "cotton" / "press0" / "frame3.jpg",
        "truncated_png": src / "denim" / "press1" / "004.png",
        "garbage_png": src / "denim" / "press1" / "002.png",
    }
    if case in ("truncated_jpg", "truncated_png"):
        _truncate(bad[case])
        name = bad[case].name
    elif case == "garbage_png":
        bad[case].write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
        name = bad[case].name
    elif case == "truncated_video":
        ref, frames = _press()
        _video(src / "denim" / "take.avi", [ref, *frames], "MJPG")
        _truncate(src / "denim" / "take.avi")
        name = "take.avi"
    elif case == "sizes":
        img = cv2.imread(str(src / "denim" / "press1" / "003.png"))
        cv2.imwrite(str(src / "denim" / "press1" / "003.png"), cv2.resize(img, (64, 48)))
        name = "003.png"
    elif case == "no_reference":
        ev = src / "cotton" / "lonely"
        _imwrite(ev / "0.png", _press()[0])
        name = "lonely"
    elif case == "loose_without_reference":  # frames beside press folders, no reference
        _imwrite(src / "cotton" / "stray.png", _press()[0])
        name = "frames lie directly in the class folder"
    else:
        (src / "silk").mkdir()
        name = "silk"
    err = _assert_failed(tmp_path, capsys, _prepare(src, tmp_path / "ds"), name)
    assert err.startswith("tacmae prepare: error:")


@pytest.mark.parametrize(
    "case, message",
    [
        ("stack", "press.tiff: a TIFF of 8 pages"),
        ("cut_tiff", "press.tiff: cannot be decoded as an image"),
        ("cut_bmp", "press.bmp: cannot be decoded as an image"),
    ],
)
def test_a_tiff_stack_or_a_cut_image_is_one_line_and_opencv_stays_quiet(
    tmp_path, capfd, case, message
):
    # Found by a user trial: a press saved as one multi-page TIFF was read as its first page
    # (7 of 8 frames dropped without a word), and a TIFF or BMP cut short had OpenCV's
    # "[ERROR] ..." lines (libtiff's two TIFF_Error, "Unexpected end of input") above the line.
    src = _folders(tmp_path / "src", events=2)
    ref, frames = _press(seed=5)
    ev = src / "denim" / "stack"
    _imwrite(ev / "reference.png", ref)
    bgr = [cv2.cvtColor(f, cv2.COLOR_RGB2BGR) for f in frames]
    if case == "stack":
        assert cv2.imwritemulti(str(ev / "press.tiff"), bgr)
    else:
        ext = ".tiff" if case == "cut_tiff" else ".bmp"
        ok, buf = cv2.imencode(ext, bgr[-1])
        (ev / f"press{ext}").write_bytes(buf.tobytes()[: len(buf) // 2])
    capfd.readouterr()
    rc = _prepare(src, tmp_path / "ds")
    err = capfd.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "ds").exists()


def test_empty_or_missing_source(tmp_path, capsys):
    (tmp_path / "src").mkdir()
    _assert_failed(tmp_path, capsys, _prepare(tmp_path / "src", tmp_path / "ds"), "src")
    _assert_failed(tmp_path, capsys, _prepare(tmp_path / "nope", tmp_path / "ds"), "nope")


def test_skip_bad_counts_and_reports(tmp_path, capsys):
    src = _folders(tmp_path / "src", events=2)
    _truncate(src / "denim" / "press1" / "004.png")
    (src / "silk").mkdir()  # a class folder without events
    assert _prepare(src, tmp_path / "ds", "--skip-bad") == 0
    assert "skipped 2 bad inputs" in capsys.readouterr().out
    info = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    reasons = " ".join(s["reason"] for s in info["skipped"])
    assert "004.png" in reasons and "silk" in reasons
    ds = data.load_dataset(tmp_path / "ds")
    assert "denim__press1" not in ds.event_ids and ds.class_names == ["cotton", "denim"]


def test_broken_manifest_is_reported_by_file(tmp_path, tiny_cfg, capsys):
    src = _folders(tmp_path / "src", events=2)
    out = data.prepare(tiny_cfg, src, tmp_path / "good", progress=False)
    rows = list(csv.DictReader((out / "manifest.csv").open()))
    (out / rows[0]["path"]).unlink()
    with pytest.raises(TacMAEError, match=rows[0]["path"].split("/")[-1]):
        data.load_dataset(out)
    rc = main(
        [
            "pretrain",
            "--config",
            "configs/tiny.py",
            "--workdir",
            str(tmp_path / "run"),
            "--data",
            str(out),
            "--quiet",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "missing file" in err and len(err.strip().splitlines()) == 1
    out2 = data.prepare(tiny_cfg, src, tmp_path / "good2", progress=False)
    text = (out2 / "manifest.csv").read_text().splitlines()
    header, first = text[0], text[1].split(",")
    first[header.split(",").index("label")] = "7"
    (out2 / "manifest.csv").write_text("\n".join([header, ",".join(first), *text[2:]]) + "\n")
    with pytest.raises(TacMAEError, match=r"manifest.csv line 2: label 7 is out of range 0..1"):
        data.load_dataset(out2)


FIRST_ROW_DAMAGE = {  # what each damage makes of the manifest's first row
    "nan_fraction": lambda rows, info: {"contact_fraction": "nan"},
    "true_fraction_above_one": lambda rows, info: {"true_fraction": "1.5"},
    "negative_frame": lambda rows, info: {"frame_index": "-1"},
    "class_name_of_another_label": lambda rows, info: {
        "label": "0",
        "class_name": info["class_names"][1],
    },
    "path_outside": lambda rows, info: {"path": "../x.png"},
    "absolute_reference": lambda rows, info: {"reference": "/tmp/ref.png"},
}


@pytest.mark.parametrize(
    "damage,needle",
    [
        ("bytes", "not UTF-8 text"),
        ("huge_field", "not a readable CSV row (field larger than field limit"),
        ("short_row", "fields, the header has"),
        ("long_row", "fields, the header has"),
        ("no_class_names", "class_names must be a non-empty list of names"),
        ("bad_image_size", "image_size must be [height, width] in pixels"),
        ("json_list", "not a complete tacmae-dataset summary"),
        ("missing_mask", "names missing file"),
        ("nan_fraction", "line 2: contact_fraction nan is not a fraction in [0, 1]"),
        ("true_fraction_above_one", "line 2: true_fraction 1.5 is not a fraction in [0, 1]"),
        ("negative_frame", "line 2: frame_index -1 is negative"),
        ("class_name_of_another_label", "is not label 0's class"),
        ("path_outside", "line 2: path '../x.png' is not a path inside the data set"),
        ("absolute_reference", "line 2: reference '/tmp/ref.png' is not a path inside"),
    ],
)
def test_damaged_dataset_files_are_one_line_errors(tmp_path, tiny_data_dir, damage, needle):
    import shutil

    ds = shutil.copytree(tiny_data_dir, tmp_path / "ds")
    manifest, summary = ds / "manifest.csv", ds / "dataset.json"
    info = json.loads(summary.read_text())
    lines = manifest.read_text().splitlines()
    if damage == "bytes":
        manifest.write_bytes(manifest.read_bytes() + b"\xff\xfe garbage\n")
    elif damage == "huge_field":
        manifest.write_text(manifest.read_text() + '"' + "0" * 200_000 + "\n")
    elif damage in ("short_row", "long_row"):
        row = lines[3].rsplit(",", 1)[0] if damage == "short_row" else lines[3] + ",extra"
        manifest.write_text("\n".join([*lines[:3], row, *lines[4:]]) + "\n")
    elif damage == "missing_mask":
        first = next(csv.DictReader(manifest.open()))
        (ds / first["mask"]).unlink()
    elif damage in FIRST_ROW_DAMAGE:
        rows = list(csv.DictReader(manifest.open(newline="")))
        rows[0] = {**rows[0], **FIRST_ROW_DAMAGE[damage](rows, info)}
        with manifest.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    else:
        if damage == "no_class_names":
            del info["class_names"]
        elif damage == "bad_image_size":
            info["image_size"] = "64x64"
        else:
            info = [1, 2]
        summary.write_text(json.dumps(info))
    with pytest.raises(TacMAEError) as e:
        data.load_dataset(ds)
    assert needle in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_prepare_reports_what_the_detector_saw(tmp_path, capsys):
    src = _folders(tmp_path / "src", events=2)
    preview = tmp_path / "preview.png"
    assert _prepare(src, tmp_path / "ds", "--preview", str(preview)) == 0
    out = capsys.readouterr().out
    assert "detected contact per class" in out and "  cotton: 16 frames" in out, out
    info = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    s = info["contact_summary"]["denim"]
    assert s["frames"] == 16 == sum(s["histogram"])
    assert s["below_partial"] + s["partial"] + s["between"] + s["adequate"] == 16
    # the growing square covers k/8 of the field: 6 of 8 frames per press above 50%... minus
    # the crop to the field's aspect; at least the last half is adequate, the first frames not
    assert s["adequate"] >= 8 and s["below_partial"] + s["partial"] >= 2
    assert cv2.imread(str(preview)) is not None


def test_no_frame_kept_names_the_cause_and_writes_nothing(tmp_path, capsys):
    # every frame is the reference plus sensor noise: nothing touches
    rng = np.random.default_rng(0)
    ref, _ = _press()
    for cls in ("cotton", "denim"):
        ev = tmp_path / "src" / cls / "press0"
        _imwrite(ev / "reference.png", ref)
        for k in range(4):
            noisy = np.clip(ref + rng.normal(0, 1.5, ref.shape), 0, 255).astype(np.uint8)
            _imwrite(ev / f"{k}.png", noisy)
    err = _assert_failed(tmp_path, capsys, _prepare(tmp_path / "src", tmp_path / "ds"), "src")
    assert "under 1% contact" in err and "reference" in err and "calibrate" in err


def test_constant_frame_is_a_one_line_error(tmp_path, capsys):
    src = _folders(tmp_path / "src", events=2)
    _imwrite(src / "denim" / "press1" / "003.png", np.zeros((*HW, 3), np.uint8))
    err = _assert_failed(tmp_path, capsys, _prepare(src, tmp_path / "ds"), "press1")
    assert "black" in err


def test_a_cut_image_of_a_data_set_is_one_line_and_opencv_stays_quiet(
    tmp_path, tiny_data_dir, capfd
):
    # A frame cut short (a copy interrupted) is refused by name before OpenCV decodes it:
    # OpenCV would log its own "[ERROR] ... IHDR" line on the process's stderr beside ours.
    import shutil

    ds = shutil.copytree(tiny_data_dir, tmp_path / "ds")
    first = next(csv.DictReader((ds / "manifest.csv").open()))
    frame = ds / first["path"]
    frame.write_bytes(frame.read_bytes()[:40])
    capfd.readouterr()
    with pytest.raises(TacMAEError, match=r"\.png: truncated or not a PNG file") as e:
        data.load_dataset(ds).images()
    assert first["path"] in str(e.value) and "\n" not in str(e.value)
    assert capfd.readouterr().err == ""


@pytest.mark.parametrize(
    "replace, kind",
    [
        (lambda im: im[..., 0], "8-bit gray"),  # one channel of it, saved as gray
        (lambda im: im.astype(np.uint16) * 257, "16-bit RGB"),
        (lambda im: np.concatenate([im, np.full_like(im[..., :1], 255)], -1), "8-bit RGBA"),
    ],
)
def test_a_frame_of_another_png_kind_is_refused_not_converted(
    tmp_path, tiny_data_dir, replace, kind
):
    # OpenCV would decode any of these into the 8-bit RGB the data set declares without a
    # word (a gray frame copied in becomes three equal channels): refused by name instead.
    import shutil

    ds = shutil.copytree(tiny_data_dir, tmp_path / "ds")
    first = next(csv.DictReader((ds / "manifest.csv").open()))
    frame = ds / first["path"]
    assert cv2.imwrite(str(frame), replace(cv2.imread(str(frame))))
    said = "the data set's images are 8-bit"
    with pytest.raises(TacMAEError, match=f"the PNG is {kind}, {said} RGB"):
        data.load_dataset(ds).images()
    mask = ds / first["mask"]  # a mask is 8-bit gray
    assert cv2.imwrite(str(mask), cv2.cvtColor(cv2.imread(str(mask)), cv2.COLOR_BGR2RGB))
    with pytest.raises(TacMAEError, match=f"the PNG is 8-bit RGB, {said} gray"):
        data.load_dataset(ds).true_masks()


def _one_line_error(capsys, code, word):
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and word in err, err


def test_an_output_inside_its_source_or_a_data_set_as_source_is_refused(tmp_path, capsys):
    """A data set written inside its source would be read as recordings by the next run."""
    src = _folders(tmp_path / "src")
    _one_line_error(capsys, _prepare(src, src / "prepared"), "lies inside the source")
    assert not (src / "prepared").exists()
    assert _prepare(src, tmp_path / "ds") == 0
    capsys.readouterr()
    _one_line_error(capsys, _prepare(tmp_path / "ds", tmp_path / "ds2"), "--data")
    (tmp_path / "ds").rename(src / "old")  # a data set moved into the recordings
    _one_line_error(capsys, _prepare(src, tmp_path / "ds3"), "a prepared tacmae data set")
    shutil.rmtree(src / "old")
    (src / "dataset.json").write_text('{"camera": "gelsight"}')  # a recording tool's own files
    (src / "cotton" / "press1" / "dataset.json").write_text("{}")
    assert _prepare(src, tmp_path / "ds3") == 0


def test_a_link_to_a_recording_read_already_is_refused(tmp_path, capsys):
    """An alias (a link to a press or a class) would store a press twice, perhaps in two
    splits; a link to a folder above it would recurse."""
    src = _folders(tmp_path / "src")
    (src / "cotton" / "press_link").symlink_to(src / "cotton" / "press1")
    _one_line_error(capsys, _prepare(src, tmp_path / "ds"), "the same recording or folder as")
    (src / "cotton" / "press_link").unlink()
    (src / "denim" / "again").symlink_to(src)  # a loop
    _one_line_error(capsys, _prepare(src, tmp_path / "ds"), "(a link)")
    (src / "denim" / "again").unlink()
    assert _prepare(src, tmp_path / "ds") == 0


def test_a_dangling_link_or_a_take_inside_an_event_is_refused(tmp_path, capsys):
    """Both were left out without a word (exit 0): a link to a press or a frame on a disk not
    mounted, and a second take saved in a folder inside the first's event folder."""
    src = _folders(tmp_path / "src", events=2)
    gone = tmp_path / "not_mounted"
    (src / "cotton" / "press7").symlink_to(gone / "press7")
    _one_line_error(capsys, _prepare(src, tmp_path / "ds"), "press7: a link to")
    (src / "cotton" / "press7").unlink()
    (src / "denim" / "press0" / "009.png").symlink_to(gone / "009.png")
    _one_line_error(capsys, _prepare(src, tmp_path / "ds"), "which does not exist")
    assert not (tmp_path / "ds").exists()
    assert _prepare(src, tmp_path / "ds", "--skip-bad") == 0  # noted, the rest kept
    info = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert any("009.png: a link to" in s["reason"] for s in info["skipped"])
    (src / "denim" / "press0" / "009.png").unlink()
    ref, frames = _press(seed=99)
    for k, f in enumerate(frames):
        _imwrite(src / "cotton" / "press1" / "retake" / f"{k:03d}.png", f)
    _one_line_error(capsys, _prepare(src, tmp_path / "ds2"), "inside the event folder")
    # with a labels file: the same for each labelled folder, unless the inner one is labelled
    labels = tmp_path / "labels.csv"
    labels.write_text("event,class\ncotton/press0,cotton\ncotton/press1,cotton\n"
                      "denim/press0,denim\ndenim/press1,denim\n")
    code = _prepare(src, tmp_path / "ds3", "--labels", str(labels))
    _one_line_error(capsys, code, "labels.csv:3: ")
    labels.write_text(labels.read_text() + "cotton/press1/retake,cotton\n")
    assert _prepare(src, tmp_path / "ds3", "--labels", str(labels)) == 0
    (src / "cotton" / "press1" / "retake").rename(src / "cotton" / "press1_retake")
    assert _prepare(src, tmp_path / "ds2") == 0
    assert "cotton__press1_retake" in data.load_dataset(tmp_path / "ds2").event_ids
    (src / "notes.txt").symlink_to(gone / "notes.txt")  # no recording: not refused
    assert _prepare(src, tmp_path / "ds4") == 0


def test_a_labels_file_naming_one_folder_two_ways_is_refused(tmp_path, capsys):
    src = tmp_path / "src"
    ref, frames = _press()
    for k, f in enumerate(frames):
        _imwrite(src / "recordings" / "take0" / f"{k}.png", f)
    _imwrite(src / "reference.png", ref)
    for second in ("recordings/take0/", "./recordings/take0"):
        (tmp_path / "labels.csv").write_text(f"event,class\nrecordings/take0,a\n{second},b\n")
        code = _prepare(src, tmp_path / "ds", "--labels", str(tmp_path / "labels.csv"))
        _one_line_error(capsys, code, "labelled again (line 2)")


def test_a_few_gelfabric_names_among_class_folders_do_not_switch_the_layout(tmp_path, capsys):
    """The layout most frames follow is read; the other kind is left out, with a note."""
    src = _folders(tmp_path / "src")
    ref, frames = _press()
    for k, f in enumerate([ref, *frames[:3]]):  # a press whose frames carry such names
        _imwrite(src / "extras" / "take" / f"F1_flat_{k}_20230101.jpg", f)
    assert _prepare(src, tmp_path / "ds") == 0
    assert "read as the folders layout: those 4 are frames" in capsys.readouterr().err
    assert set(data.load_dataset(tmp_path / "ds").class_names) == {"cotton", "denim", "extras"}


def test_one_rgb_image_saved_as_npy_is_refused(tmp_path, capsys):
    src = tmp_path / "src"
    ref, frames = _press()
    (src / "cotton").mkdir(parents=True)
    np.save(src / "cotton" / "a.npy", frames[0])
    _imwrite(src / "cotton" / "reference.png", ref)
    _one_line_error(capsys, _prepare(src, tmp_path / "ds"), "one 3-channel image?")


def test_a_preview_name_opencv_cannot_write_is_refused_before_any_work(tmp_path, capsys):
    src = _folders(tmp_path / "src")
    code = _prepare(src, tmp_path / "ds", "--preview", str(tmp_path / "preview"))
    _one_line_error(capsys, code, "OpenCV can write")
    assert not (tmp_path / "ds").exists()


def test_a_jpeg_is_whole_through_its_segments_and_scans():
    """`jpeg_whole`: baseline, progressive and restart-marker JPEGs, with or without a
    camera's trailer after the end marker, are whole; cut short anywhere they are not, even
    where an EXIF-style thumbnail (a whole JPEG inside an APP1 segment) keeps its own end
    marker near the start."""
    ref, _ = _press()
    thumb = cv2.imencode(".jpg", ref[::8, ::8])[1].tobytes()
    app1 = b"\xff\xe1" + (len(thumb) + 8).to_bytes(2, "big") + b"Exif\x00\x00" + thumb
    for params in ([], [cv2.IMWRITE_JPEG_PROGRESSIVE, 1], [cv2.IMWRITE_JPEG_RST_INTERVAL, 4]):
        plain = cv2.imencode(".jpg", ref, params)[1].tobytes()
        for blob in (plain, plain[:2] + app1 + plain[2:]):
            assert cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR) is not None
            assert ingest.jpeg_whole(blob)
            assert ingest.jpeg_whole(blob + bytes(5000) + b"\xff\xd8 a trailer")
            for keep in (0.3, 0.7, 0.95, 0.999):
                assert not ingest.jpeg_whole(blob[: int(len(blob) * keep)])
            assert not ingest.jpeg_whole(blob[:-2])
    assert not ingest.jpeg_whole(b"\x89PNG\r\n\x1a\n")
