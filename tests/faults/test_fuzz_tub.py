"""Fuzz of ``finetune import`` on a Donkeycar tub (hypothesis; issue 27's "Done when"): random manifest lines
and catalog metadata (paths, deleted_indexes), random record fields (any JSON value, numbers beyond a float,
nesting too deep to parse, raw garbage lines), random image names (``../``, absolute, NUL, symlinks out of the
tub, missing) and random image bytes (good JPEGs, other sizes, headers claiming 65000x65000, cut files, noise).

Whatever the tub holds: the import exits 0 or 2 (2 with exactly one error line, never a traceback); nothing
outside the output folder is written (the tub and the files beside it are byte-for-byte unchanged, no hidden
partial run is left); nothing outside the tub is opened (an audit hook records every file the process opens
while the import runs) and the JPEG planted outside it is in no run."""
import contextlib
import io
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "inference"))
from image_bombs import jpeg_claiming, png_claiming  # noqa: E402 - the on-vehicle tests' bombs

from finetune.cli import main as cli_main  # noqa: E402
from inference.recording import RunReader  # noqa: E402

INPUTS = ["cam/image_array", "user/angle", "user/throttle", "user/mode"]
TYPES = ["image_array", "float", "float", "str"]


def _jpeg(value, h=120, w=160) -> bytes:
    img = np.zeros((h, w, 3), np.uint8)
    img[:, :, 0], img[:, :, 1] = value, 255 - value
    return cv2.imencode(".jpg", img)[1].tobytes()


GOOD_JPEGS = [_jpeg(10), _jpeg(80), _jpeg(150)]
SECRET = cv2.imencode(".jpg", np.full((120, 160, 3), (13, 200, 77), np.uint8))[1].tobytes()
IMAGE_BYTES = st.one_of(
    st.sampled_from([_jpeg(10), _jpeg(80), _jpeg(150), _jpeg(200, 60, 80), jpeg_claiming(65000, 65000),
                     jpeg_claiming(9000, 100), png_claiming(30000, 30000), _jpeg(30)[:300], b"", b"\xff\xd8\xff",
                     cv2.imencode(".png", np.zeros((120, 160, 3), np.uint8))[1].tobytes()]),
    st.binary(max_size=48))

# "@ROOT@" is the example's folder (absolute paths need it); images/link.jpg and images/dirlink lead outside.
NAMES = st.one_of(
    st.sampled_from(["0.jpg", "1.jpg", "2.jpg", "3.jpg", "../images/1.jpg", "../../outside/secret.jpg",
                     "@ROOT@/outside/secret.jpg", "link.jpg", "dirlink/secret.jpg", "a\x00b.jpg", "", "missing.jpg",
                     "../manifest.json", ".", "/etc/passwd", "0.jpg\n"]),
    st.text(max_size=12))
JSON_ANY = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=8)),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=6)
# JSON text json.dumps does not write: numbers beyond a float, nesting deeper than the parser's recursion.
RAW_TOKENS = st.sampled_from(["1e400", "-1e400", "1" + "0" * 400, "[" * 3000, "NaN", "Infinity", '"\\ud800"'])
CATALOG_PATHS = st.sampled_from(["catalog_0.catalog", "catalog_1.catalog", "/etc/passwd", "../outside/outside.catalog",
                                 "link.catalog", "catalog_0\x00.catalog", "images", "missing.catalog",
                                 "@ROOT@/outside/outside.catalog"])


def _pick(draw, good, bad, hostility: int):
    """A draw of ``bad`` in ``hostility`` of 100 cases, else of ``good``. Each tub has one hostility (3, 10 or
    30%) for all its parts, so that many tubs get past the manifest into records and images while others are
    hostile everywhere."""
    return draw(bad if draw(st.sampled_from(range(100))) >= 100 - hostility else good)  # shrinks towards good


@st.composite
def records(draw, hostility: int):
    def pick(good, bad):
        return _pick(draw, good, bad, hostility)

    rec = {"cam/image_array": pick(st.sampled_from(["0.jpg", "1.jpg", "2.jpg", "3.jpg"]), NAMES),
           "user/angle": pick(st.floats(-1, 1), JSON_ANY),
           "user/throttle": pick(st.floats(-1, 1), JSON_ANY),
           "user/mode": pick(st.sampled_from(["user", "local", "local_angle", "pilot"]), JSON_ANY),
           "_index": pick(st.integers(0, 12), JSON_ANY),
           "_timestamp_ms": pick(st.integers(1_700_000_000_000, 1_700_000_100_000), JSON_ANY)}
    for key in pick(st.just(()), st.sets(st.sampled_from(sorted(rec)), min_size=1, max_size=2)):
        del rec[key]
    line = json.dumps(rec)
    raw = pick(st.none(), st.tuples(st.sampled_from(sorted(rec) or ["x"]), RAW_TOKENS))
    if raw is not None and raw[0] in rec:
        line = json.dumps(dict(rec, **{raw[0]: "@@"})).replace('"@@"', raw[1], 1)
    return pick(st.just(line), st.one_of(RAW_TOKENS, st.text(max_size=20)))


@st.composite
def tubs(draw):
    hostility = draw(st.sampled_from([3, 10, 30]))

    def pick(good, bad):
        return _pick(draw, good, bad, hostility)

    good_paths = st.sampled_from([["catalog_0.catalog"], ["catalog_0.catalog", "catalog_1.catalog"]])
    catalogs = {"paths": pick(good_paths, st.one_of(st.lists(CATALOG_PATHS, min_size=1, max_size=3), JSON_ANY)),
                "current_index": 12, "max_len": 6,
                "deleted_indexes": pick(st.lists(st.integers(0, 12), max_size=3), JSON_ANY)}
    speed = draw(st.booleans())
    manifest = [json.dumps(pick(st.just(INPUTS + ["car/speed"] * speed), JSON_ANY)),
                json.dumps(pick(st.just(TYPES + ["float"] * speed), JSON_ANY)),
                json.dumps(draw(st.one_of(st.just({}), JSON_ANY))), json.dumps({"created_at": 1700000000.0}),
                json.dumps(pick(st.just(catalogs), JSON_ANY))]
    if pick(st.just(False), st.just(True)):
        k = draw(st.integers(0, 4))
        manifest[k] = draw(st.one_of(RAW_TOKENS, st.text(max_size=20)))
    manifest = manifest[:pick(st.just(5), st.sampled_from([4, 0]))]
    return {"manifest": manifest,
            "catalog_0.catalog": draw(st.lists(records(hostility), min_size=1, max_size=5)),
            "catalog_1.catalog": draw(st.lists(records(hostility), max_size=3)),
            "images": draw(st.lists(st.sampled_from(GOOD_JPEGS) if hostility < 10 else IMAGE_BYTES,
                                    min_size=1, max_size=4)),
            "on_bad": draw(st.sampled_from(["fatal", "skip"]))}


_OPENED = None  # the paths opened while an import runs (a list), else None


def _audit(event, args):
    if _OPENED is not None and event == "open" and isinstance(args[0], (str, bytes, os.PathLike)):
        _OPENED.append(os.fsdecode(args[0]))


_HOOKED = []


def _snapshot(root: Path, skip: Path):
    """Every entry under ``root`` but ``skip``: (relative path, link target or file bytes or 'dir')."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(str(root)):
        dirnames[:] = sorted(d for d in dirnames if Path(dirpath, d) != skip)
        for name in dirnames + filenames:
            p = Path(dirpath, name)
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = ("link", os.readlink(str(p)))
            elif p.is_dir():
                out[rel] = ("dir",)
            else:
                out[rel] = ("file", p.read_bytes())
        dirnames[:] = [d for d in dirnames if not Path(dirpath, d).is_symlink()]
    return out


def _build(root: Path, tub_spec) -> Path:
    outside = root / "outside"
    outside.mkdir()
    (outside / "secret.jpg").write_bytes(SECRET)
    rec = {"cam/image_array": str(outside / "secret.jpg"), "user/angle": 0.0, "user/throttle": 0.3,
           "user/mode": "user", "_index": 0, "_timestamp_ms": 1700000000000}
    (outside / "outside.catalog").write_text(json.dumps(rec) + "\n" + json.dumps(
        dict(rec, **{"cam/image_array": "../../outside/secret.jpg", "_index": 1})) + "\n")
    tub = root / "tub"
    (tub / "images").mkdir(parents=True)
    for k, data in enumerate(tub_spec["images"]):
        (tub / "images" / ("%d.jpg" % k)).write_bytes(data)
    (tub / "images" / "link.jpg").symlink_to(outside / "secret.jpg")
    (tub / "images" / "dirlink").symlink_to(outside, target_is_directory=True)
    (tub / "link.catalog").symlink_to(outside / "outside.catalog")
    for cat in ("catalog_0.catalog", "catalog_1.catalog"):
        lines = [ln.replace("@ROOT@", str(root)) for ln in tub_spec[cat]]
        (tub / cat).write_text("".join(ln + "\n" for ln in lines), encoding="utf-8", errors="surrogatepass")
        (tub / (cat + "_manifest")).write_text("{}\n")
    (tub / "manifest.json").write_text("".join(ln.replace("@ROOT@", str(root)) + "\n" for ln in tub_spec["manifest"]),
                                       encoding="utf-8", errors="surrogatepass")
    return tub


@settings(max_examples=120, deadline=None, suppress_health_check=list(HealthCheck))
@given(spec=tubs())
def test_fuzz_tub_import(spec):
    global _OPENED
    if not _HOOKED:  # an audit hook cannot be removed: one per process, idle while _OPENED is None
        sys.addaudithook(_audit)
        _HOOKED.append(True)
    root = Path(tempfile.mkdtemp(prefix="fuzz_tub_")).resolve()
    try:
        tub = _build(root, spec)
        runs = root / "runs"
        out = runs / "run_000"
        before = _snapshot(root, runs)
        err = io.StringIO()
        _OPENED = []
        try:
            with contextlib.redirect_stderr(err):
                rc = cli_main(["import", str(tub), "--out", str(out), "--on-bad", spec["on_bad"]])
        finally:
            opened, _OPENED = _OPENED, None
        text = err.getvalue()
        assert rc in (0, 2), text
        event("exit %d" % rc)  # --hypothesis-show-statistics: how many tubs get through
        assert "Traceback" not in text
        if rc == 2:
            assert len([ln for ln in text.splitlines() if "error:" in ln]) == 1, text
        # Nothing written outside --out: the tub and its neighbours as they were, no partial run left.
        assert _snapshot(root, runs) == before
        left = sorted(p.name for p in runs.iterdir()) if runs.exists() else []
        assert left == (["run_000"] if rc == 0 else []), left
        # Nothing read from outside the tub.
        outside = str(root / "outside") + os.sep
        for p in opened:
            real = os.path.realpath(p)
            assert not real.startswith(outside) and real != "/etc/passwd", "opened %s (%s)" % (p, real)
        if rc == 0:
            frames = sorted((out / "frames").iterdir())
            assert len(frames) == len(RunReader(out).rows) > 0
            assert all(f.read_bytes() != SECRET for f in frames)
    finally:
        shutil.rmtree(str(root), ignore_errors=True)
