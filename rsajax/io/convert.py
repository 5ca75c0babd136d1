"""Convert the paper's release folder into the project's model files.

    python -m rsajax.convert SRC_DIR DST_DIR     (the command: rsajax.convert)

``SRC_DIR`` is the release's ``ppo/models`` folder (``behavioral_cloning_agents_lunar/``,
``behavioral_cloning_agents_drone/``, ``lunar_lander_agent/``, ``drone_reacher_agent/``,
``pretrained_lunar/``, ``pretrained_drone/``, each with ``ckpts/<step>.pt``). ``DST_DIR`` gets
one ``.npz`` model file per model (:mod:`rsajax.io.model_files`) and ``manifest.json``::

    bc_lunar/bc0.npz ...   bc_drone/bc0.npz ...   lunar_expert.npz   drone_expert.npz
    copilot_lunar.npz      copilot_drone.npz      manifest.json

Every file is read with the restricted unpickler, validated, and written without pickle.
Nothing is overwritten: a ``DST_DIR`` that exists and is not empty is refused. The loaders in
:mod:`rsajax.io.release` and :mod:`rsajax.pilots.surrogates` accept the converted files and the
``.pt`` files alike.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

from rsajax.io import release as rsa
from rsajax.io import torch_pickle
from rsajax.io.atomic import write_atomically
from rsajax.io.model_files import ModelFileError, save_model

__all__ = ["ConvertError", "convert_release"]

MANIFEST_FORMAT = "rsajax-models"
MANIFEST_VERSION = 1


class ConvertError(ValueError):
    """The source folder is not a release folder, or the destination is not free."""


def _latest_checkpoint(folder: Path) -> Path:
    ckpts = sorted((folder / "ckpts").glob("*.pt"), key=lambda p: (len(p.stem), p.stem))
    if not ckpts:
        raise ConvertError(f"{folder}: no ckpts/*.pt checkpoint")
    return ckpts[-1]


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _obs_note(ckpt: dict) -> dict | None:
    stats = rsa.obs_stats_of_checkpoint(ckpt)
    if stats is None:
        return None
    mean, std = stats
    return {
        "mean": [float(v) for v in mean],
        "std": [float(v) for v in std],
        "note": "as stored in the source checkpoint; pilots normalise with the world's "
        "OBS_MEAN/OBS_STD (the spec's), which is what the released code fed these models",
    }


def _gaussian_layout(in_size: int, action_size: int) -> dict:
    return {
        "module": "GaussianPolicy",
        "in_size": in_size,
        "action_size": action_size,
        "hidden": [128, 128],
    }


def _plan(src: Path) -> list[tuple[str, str, str, Path]]:
    """(name, kind, world, source file) for every model found in ``src``."""
    plan = []
    for world in ("lunar", "drone"):
        bc_root = src / f"behavioral_cloning_agents_{world}"
        if bc_root.is_dir():
            people = [d for d in bc_root.iterdir() if (d / "ckpts").is_dir()]
            key = [
                (int(m.group(1)) if (m := re.fullmatch(r"bc(\d+)", d.name)) else 1 << 30, d.name)
                for d in people
            ]
            for _, name in sorted(key):
                plan.append(
                    (f"bc_{world}/{name}", "bc_pilot", world, _latest_checkpoint(bc_root / name))
                )
    singles = [
        ("lunar_lander_agent", "lunar_expert", "lunar_expert", "lunar"),
        ("drone_reacher_agent", "drone_expert", "drone_expert", "drone"),
        ("pretrained_lunar", "copilot_lunar", "copilot", "lunar"),
        ("pretrained_drone", "copilot_drone", "copilot", "drone"),
    ]
    for folder, name, kind, world in singles:
        if (src / folder).is_dir():
            plan.append((name, kind, world, _latest_checkpoint(src / folder)))
    if not plan:
        raise ConvertError(f"{src}: no release models found (expected e.g. lunar_lander_agent/)")
    return plan


def _convert_one(kind: str, world: str, path: Path) -> tuple[dict, dict]:
    ckpt = torch_pickle.read_checkpoint(path)
    header: dict = {"kind": kind, "world": world, "source": path.name, "sha256": _sha256(path)}
    obs = _obs_note(ckpt)
    if obs is not None:
        header["obs_normalisation"] = obs
    if kind == "bc_pilot":
        params = rsa.load_bc_pilot(path, world=world)
        n_in, n_act = rsa.BC_LAYOUTS[world]
        header["layout"] = {"policy": _gaussian_layout(n_in, n_act)}
        return header, {"policy": params}
    if kind == "lunar_expert":
        header["layout"] = {
            "policy": {"module": "TanhPolicy", "in_size": 9, "action_size": 2, "hidden": [256, 256]}
        }
        return header, {"policy": rsa.load_lunar_expert(path)}
    if kind == "drone_expert":
        policy, value = rsa.load_drone_expert(path, with_value=True)
        header["layout"] = {
            "policy": _gaussian_layout(15, 4),
            "value": {"module": "ValueNet", "in_size": 15, "hidden": [128, 128]},
        }
        return header, {"policy": policy, "value": value}
    copilot = rsa.load_copilot(path, world=world)
    n_in, n_act = rsa.COPILOT_LAYOUTS[world]
    header["layout"] = {
        "policy": _gaussian_layout(n_in, n_act),
        "value": {"module": "ValueNet", "in_size": n_in, "hidden": [128, 128]},
    }
    header["lambda_param"] = copilot["lambda_param"]
    header["sees_goal"] = True
    return header, {"policy": copilot["policy"], "value": copilot["value"]}


def convert_release(src: str | os.PathLike, dst: str | os.PathLike) -> dict:
    """Convert every model in ``src`` into ``dst``; returns the manifest written.

    All models are read and validated before anything is written, so a bad file leaves
    ``dst`` untouched.
    """
    src, dst = Path(src), Path(dst)
    if not src.is_dir():
        raise ConvertError(f"{src}: not a folder")
    if dst.exists() and (not dst.is_dir() or any(dst.iterdir())):
        raise ConvertError(f"{dst}: exists and is not an empty folder; refusing to overwrite")
    converted = []
    for name, kind, world, path in _plan(src):
        header, trees = _convert_one(kind, world, path)
        converted.append((name, header, trees, path))
    dst.mkdir(parents=True, exist_ok=True)
    entries = []
    for name, header, trees, path in converted:
        file = dst / f"{name}.npz"
        try:
            save_model(file, header, trees)
        except ModelFileError as exc:
            raise ConvertError(str(exc)) from None
        entries.append(
            {
                "name": name,
                "kind": header["kind"],
                "world": header["world"],
                "file": f"{name}.npz",
                "source": str(path.relative_to(src)),
                "sha256": header["sha256"],
            }
        )
    manifest = {
        "format": MANIFEST_FORMAT,
        "version": MANIFEST_VERSION,
        "source": str(src.resolve()),
        "models": entries,
    }
    write_atomically(dst / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    return manifest
