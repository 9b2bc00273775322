"""Expert demonstrations in torchrl's TED layout, cached on disk with tensordict memmap.

The dataset is a flat TensorDict (one row per step, ``is_init`` marking
trajectory starts, the step's successor under ``next``), written with
``memmap_`` to ``data/`` beside ``dataset.json``: the generating parameters, the seed, the
library versions and a SHA-256 of every file. A cache whose parameters differ,
or whose files are missing, truncated or corrupt, is never used: it is
regenerated, with a message saying why.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import tensordict
import torch
import torchrl
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers import ImmutableDatasetWriter, RandomSampler

import lexalm

from .config import Config
from .env import ToyCarEnv
from .expert import Expert

KEYS = ("observation", "state", "action", "d_ped", "ped_visible", "progress", "lateral", "step_count", "collided")
NEXT_KEYS = ("observation", "state", "done", "terminated", "truncated", "reward", "collided", "ped_visible")
FORMAT = 1


def generate(cfg: Config, n: int, seed: int) -> TensorDict:
    """Roll the expert out ``n`` times for ``demo_time`` seconds; returns the flat TED tensordict."""
    steps = round(cfg.demo_time / cfg.env.dt)
    env = ToyCarEnv(cfg.env, batch_size=n, max_steps=steps, seed=seed)
    with torch.no_grad():
        expert = Expert(cfg.expert, cfg.env, seed=seed + 1)
        ro = env.rollout(steps, policy=expert, break_when_any_done=False, return_contiguous=False)
    td = ro.select(*KEYS, *(("next", k) for k in NEXT_KEYS)).contiguous()
    td.set("is_init", td.get("step_count") == 0)
    td.set("traj_id", torch.arange(n).unsqueeze(1).expand(n, steps).unsqueeze(-1).clone())
    return td.reshape(-1).contiguous()


def parameters(cfg: Config, n: int, seed: int) -> dict:
    return {"format": FORMAT, "n": n, "seed": seed, "demo_time": cfg.demo_time, "env": cfg.to_dict()["env"],
            "expert": cfg.to_dict()["expert"]}  # fmt: skip


def _digest(root: Path) -> dict[str, str]:
    out = {}
    for f in sorted(p for p in (root / "data").rglob("*") if p.is_file()):
        out[str(f.relative_to(root))] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def _why_unusable(root: Path, params: dict) -> str | None:
    if not root.is_dir():
        return "it is not a directory"
    meta_file = root / "dataset.json"
    if not meta_file.is_file():
        return "no dataset.json"
    try:
        meta = json.loads(meta_file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        return f"dataset.json cannot be read ({type(err).__name__})"
    if not isinstance(meta, dict):
        return f"dataset.json is not a JSON object (a {type(meta).__name__})"
    if meta.get("parameters") != json.loads(json.dumps(params)):
        return "it was generated with other parameters"
    if _digest(root) != meta.get("sha256"):
        return "its files are missing, truncated or corrupt (checksums differ)"
    return None


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def load_or_generate(cfg: Config, root: Path, n: int, seed: int, log=print) -> TensorDict:
    """The cached dataset at ``root`` if it is intact and matches; else a fresh one (written there).

    The fresh one is written to a temporary directory of its own beside ``root`` and renamed into place, so that a
    reader never sees a part of it; if another process put an intact cache there first, that one is used.
    """
    params = parameters(cfg, n, seed)
    root = Path(root)
    if root.exists() or root.is_symlink():
        why = _why_unusable(root, params)
        if why is None:
            return TensorDict.load_memmap(root / "data")
        log(f"dataset cache {root} not used: {why}; regenerating")
        _remove(root)
    td = generate(cfg, n, seed)
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.", suffix=".tmp", dir=root.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # a directory's usual mode, not mkdtemp's private 0700
    try:
        td.memmap_(tmp / "data")
        versions = {"torch": torch.__version__, "torchrl": torchrl.__version__, "tensordict": tensordict.__version__,
                    "lexalm": lexalm.__version__}  # fmt: skip
        meta = {"parameters": params, "versions": versions, "sha256": _digest(tmp), "rows": td.shape[0]}
        (tmp / "dataset.json").write_text(json.dumps(meta, indent=1))
        try:
            os.rename(tmp, root)
        except OSError:  # another process wrote the cache meanwhile
            if _why_unusable(root, params) is not None:
                _remove(root)
                os.rename(tmp, root)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return TensorDict.load_memmap(root / "data")


def replay_buffer(td: TensorDict, batch_size: int, device: torch.device | str = "cpu") -> TensorDictReplayBuffer:
    """A uniform sampler over the immutable dataset; samples carry their row numbers under ``index``."""
    return TensorDictReplayBuffer(
        storage=TensorStorage(td, device=device),
        sampler=RandomSampler(),
        writer=ImmutableDatasetWriter(),
        batch_size=batch_size,
    )
