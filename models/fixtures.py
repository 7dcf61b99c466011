"""Tiny exported models for the vehicle-path tests (which have no torch):

  python -m models.fixtures          # writes tests/data/tiny_cil.onnx and tests/data/tiny_lstm.onnx

Each is a 1/8-width instance with small FC layers, random weights from a fixed seed, the full metadata
and the real graph structure (conv stack, branches, in-graph selection; the LSTM one takes T=4 frames).
Their outputs mean nothing; their shapes, names and metadata are exactly those of a full model.
tests/models/test_fixtures.py checks the committed files are current.
"""
import argparse
import logging
from pathlib import Path
from typing import Dict, List, Optional

import torch

from models.export import export_onnx
from models.registry import build_model

DATA_DIR = Path(__file__).resolve().parent.parent / "tests" / "data"

TINY_FC = dict(image_fc=(32, 32), speed_fc=(8, 8), join_fc=32, branch_fc=(16, 16), speed_head_fc=(16, 16))
TINY_SEQ = dict(sequence_length=4, lstm_hidden=16, attention_dim=8)
# Config overrides of a tiny instance of every architecture (tests, fixtures): 1/8 width, small FCs.
TINY: Dict[str, dict] = {
    "cil": dict(width=0.125, **TINY_FC),
    "supercam3d": dict(width=0.125, **TINY_FC, **TINY_SEQ),
    "supercam_lstm": dict(width=0.125, **TINY_FC, **TINY_SEQ),
    "supercam_lstm_attn": dict(width=0.125, **TINY_FC, **TINY_SEQ),
}
# name -> (architecture, config overrides)
FIXTURES: Dict[str, tuple] = {
    "tiny_cil": ("cil", TINY["cil"]),
    # Trained-at-10-fps history (0.1 s between its 4 frames), like the bundled SuperCam: the vehicle tests see a
    # sequence model whose metadata carries frame_spacing_s.
    "tiny_lstm": ("supercam_lstm", dict(TINY["supercam_lstm"], frame_spacing_s=0.1)),
}
SEED = 0
# Fixed provenance so that regenerating gives the same metadata (no clock, no commit).
PROVENANCE = {"created": "", "git_commit": "", "init": "random", "seed": SEED, "fixture": True}


def build_tiny(arch: str, seed: int = SEED) -> torch.nn.Module:
    torch.manual_seed(seed)
    return build_model(arch, **TINY[arch]).eval()


def build_fixture(name: str) -> torch.nn.Module:
    arch, overrides = FIXTURES[name]
    torch.manual_seed(SEED)
    return build_model(arch, **overrides).eval()


def write_fixtures(out_dir: Path = DATA_DIR) -> List[Path]:
    paths = []
    for name in FIXTURES:
        paths.append(export_onnx(build_fixture(name), Path(out_dir) / (name + ".onnx"), provenance=PROVENANCE))
    return paths


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m models.fixtures", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=str(DATA_DIR), help="folder (default %(default)s)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    for path in write_fixtures(Path(args.out)):
        print("wrote %s (%d bytes)" % (path, path.stat().st_size))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
