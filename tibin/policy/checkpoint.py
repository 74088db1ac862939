"""Checkpoint files of the trained agent: payload, save and load, setting checks, the model they
describe.

A checkpoint (``torch.save`` of a dict, written atomically) holds the model, the training
arguments, the step counter and the *setting* it was trained for (container, support rule,
rotation, item source); ``latest.pt`` adds the optimizer, the reward normaliser, the RNG states
and the env state for an exact resume. Loading it for another setting is a clear error.

Loading never runs code from the file: ``torch.load(..., weights_only=True)`` only, which
unpickles tensors and plain Python data and refuses everything else. A file is also refused
(one :class:`CheckpointError` line) when its zip records fail their CRC-32 check, when the
SHA-256 of its content (``sha256``, written by :func:`save_checkpoint` over every key, tensor
dtype, shape and byte) does not match, when a key or type that tibin reads is missing or wrong,
or when a model weight is NaN or infinite.
"""

from __future__ import annotations

import hashlib
import math
import os
import zipfile
from pathlib import Path

import torch

from .._io import atomic_write, load_weights_only
from ..features import LEGACY_NUM_FEATURES, NUM_FEATURES
from ..types import (
    GRID_SELECTIONS,
    MAX_STABLE_MARGIN_TICKS,
    NUM_ACTIONS,
    STABLE_MARGIN_TICKS,
    SUPPORT_RULES,
)
from .model import ENCODERS, PRIOR_RULES, ActorCritic

CHECKPOINT_FORMAT = "tibin-hhppo/1"
PRETRAINED_DIR = Path(__file__).with_name("pretrained")
"""The shipped agents (``pretrained:NAME``; package data)."""
#: the payload key of the content hash (:func:`content_digest` of every other key)
DIGEST_KEY = "sha256"


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable, or for another setting (one clear line)."""


def setting_of(spec, source_name: str) -> dict:
    return {
        "container_dims": list(spec.container_dims),
        "support_rule": spec.support_rule,
        "stable_margin_ticks": int(spec.stable_margin_ticks),
        "allow_rotation": bool(spec.allow_rotation),
        "max_eps": int(spec.max_eps),
        "items": source_name,
    }


def agent_checkpoint(
    args: dict, spec, source_name: str, model, update: int = 0, global_step: int = 0
) -> dict:
    """The slim checkpoint of a trained agent (``final.pt``, ``best.pt``; a resumable
    ``latest.pt`` adds the training state): its training ``args``, the setting it was trained
    for, the model's weights and how far training got."""
    return {
        "args": args,
        "setting": setting_of(spec, source_name),
        "model": model.state_dict(),
        "update": update,
        "global_step": global_step,
    }


def _feed(h, obj) -> None:
    """Update the hash ``h`` with ``obj``'s type, structure and values (a canonical encoding:
    dict keys in sorted order, tensors by dtype, shape and bytes)."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}:".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, dict):
        h.update(f"D{len(obj)}:".encode())
        for key in sorted(obj, key=repr):
            _feed(h, key)
            _feed(h, obj[key])
    elif isinstance(obj, (list, tuple)):
        h.update(f"{'L' if isinstance(obj, list) else 'U'}{len(obj)}:".encode())
        for v in obj:
            _feed(h, v)
    elif isinstance(obj, str):
        b = obj.encode()
        h.update(f"S{len(b)}:".encode() + b)
    elif obj is None or isinstance(obj, (bool, int, float)):
        h.update(f"{type(obj).__name__}:{obj!r};".encode())
    else:
        raise TypeError(f"a checkpoint cannot hold a {type(obj).__name__}")


def content_digest(payload: dict) -> str:
    """SHA-256 of the payload's content, :data:`DIGEST_KEY` left out."""
    h = hashlib.sha256()
    _feed(h, {k: v for k, v in payload.items() if k != DIGEST_KEY})
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike, payload: dict) -> Path:
    """``torch.save(payload)`` with its format tag and content hash, through a temporary file
    and a rename (never a torn file)."""
    payload = {"format": CHECKPOINT_FORMAT, **{k: v for k, v in payload.items() if k != DIGEST_KEY}}
    payload[DIGEST_KEY] = content_digest(payload)
    return atomic_write(path, lambda tmp: torch.save(payload, tmp))


def _require(cond: bool, where: str, what: str) -> None:
    if not cond:
        raise CheckpointError(f"{where} is not a valid tibin checkpoint: {what}")


def _is_int(v, low: int = 0) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= low


#: the values of the :data:`MODEL_SHAPE_ARGS` added later, for checkpoints and scripts without them
SHAPE_DEFAULTS = {"patch": 0, "attention": 0, "afterstate": 0}


def _check_schema(data: dict, where: str) -> None:
    """Every key and type that loading and using a checkpoint reads (one line if not)."""
    for key in ("args", "setting", "model"):
        _require(isinstance(data.get(key), dict), where, f"no {key!r} dict")
    s, a, model = data["setting"], data["args"], data["model"]
    dims = s.get("container_dims")
    _require(
        isinstance(dims, (list, tuple)) and len(dims) == 3 and all(_is_int(d, 1) for d in dims),
        where,
        "setting 'container_dims' must be 3 positive integers",
    )
    _require(
        s.get("support_rule") in SUPPORT_RULES, where, f"setting 'support_rule' not one of {SUPPORT_RULES}"
    )
    _require(isinstance(s.get("allow_rotation"), bool), where, "setting 'allow_rotation' must be a bool")
    _require(
        _is_int(s.get("stable_margin_ticks", STABLE_MARGIN_TICKS), 0)
        and s.get("stable_margin_ticks", STABLE_MARGIN_TICKS) <= MAX_STABLE_MARGIN_TICKS,
        where,
        f"setting 'stable_margin_ticks' must be an integer in 0..{MAX_STABLE_MARGIN_TICKS}",
    )
    _require(isinstance(s.get("items"), str), where, "setting 'items' must be a string")
    for key in ("hidden", "channels"):
        _require(_is_int(a.get(key), 1), where, f"args {key!r} must be a positive integer")
    _require(
        a.get("invalid_action") in ("penalty", "mask"), where, "args 'invalid_action' not penalty or mask"
    )
    mode = a.get("action_mode", "ep")
    _require(mode in ("ep", "grid"), where, "args 'action_mode' not ep or grid")
    if mode == "grid":
        _require(_is_int(a.get("grid_actions"), 1), where, "args 'grid_actions' must be a positive integer")
        _require(
            a.get("grid_selection") in GRID_SELECTIONS,
            where,
            f"args 'grid_selection' not one of {GRID_SELECTIONS}",
        )
    _require(a.get("encoder", "pool") in ENCODERS, where, f"args 'encoder' not one of {ENCODERS}")
    _require(
        a.get("prior_rule", "priority") in PRIOR_RULES, where, f"args 'prior_rule' not one of {PRIOR_RULES}"
    )
    prior = a.get("prior", 0.0)
    _require(
        isinstance(prior, (int, float)) and not isinstance(prior, bool) and math.isfinite(prior),
        where,
        "args 'prior' must be a finite number",
    )
    for key, default in SHAPE_DEFAULTS.items():
        _require(_is_int(a.get(key, default)), where, f"args '{key}' must be an integer >= 0")
    _require(
        _is_int(a.get("num_features"), LEGACY_NUM_FEATURES) and a["num_features"] <= NUM_FEATURES,
        where,
        f"args 'num_features' must be an integer in {LEGACY_NUM_FEATURES}..{NUM_FEATURES} "
        "(a checkpoint from a newer tibin?)",
    )
    _require(
        all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in model.items()),
        where,
        "'model' must map names to tensors",
    )
    for name, t in model.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CheckpointError(f"{where} has NaN or infinite weights in {name!r}: refused")


def load_checkpoint(path: str | os.PathLike) -> dict:
    """The payload of a tibin checkpoint, checked (see the module docstring); a
    :class:`CheckpointError` line for anything else. Never runs code from the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, RuntimeError, NotImplementedError):
        raise CheckpointError(
            f"checkpoint {path} is not readable: not a torch zip file, or damaged"
        ) from None
    if bad is not None:
        raise CheckpointError(f"checkpoint {path} is corrupt: record {bad!r} fails its CRC check")
    data = load_weights_only(path, CheckpointError, f"checkpoint {path}", "tensors and plain data")
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a tibin HHPPO checkpoint")
    if DIGEST_KEY in data:
        try:
            digest = content_digest(data)
        except TypeError as exc:
            raise CheckpointError(f"checkpoint {path} is not valid: {exc}") from None
        if data[DIGEST_KEY] != digest:
            raise CheckpointError(f"checkpoint {path} is corrupt: its content does not match its sha256")
    _migrate_args(data)  # after the hash check: the hash is over the file as written
    _check_schema(data, str(path))
    return data


#: argument values renamed since: a checkpoint written before keeps loading (and resuming)
LEGACY_ARG_VALUES = {"action_mode": {"hhppo": "ep"}, "reward": {"hhppo": "paper"}}


def _migrate_args(data: dict) -> None:
    """Rename the old values of :data:`LEGACY_ARG_VALUES` in ``data["args"]`` (in place), and
    give a checkpoint from before ``num_features`` existed the features it was trained on
    (:data:`~tibin.features.LEGACY_NUM_FEATURES`)."""
    args = data.get("args")
    if isinstance(args, dict):
        args.setdefault("num_features", LEGACY_NUM_FEATURES)
        for key, renamed in LEGACY_ARG_VALUES.items():
            if isinstance(args.get(key), str) and args[key] in renamed:
                args[key] = renamed[args[key]]


def load_model_state(model, state: dict, where: str) -> None:
    """``model.load_state_dict(state)``, a :class:`CheckpointError` if the shapes differ (a
    checkpoint from a tibin with other action features or another architecture)."""
    try:
        model.load_state_dict(state)
    except RuntimeError:
        raise CheckpointError(
            f"{where} does not fit this tibin's model (made with other action features or layer "
            "sizes; retrain it with scripts/train_taichi.py)"
        ) from None


def check_setting(data: dict, spec, where: str, same_rule: bool = True) -> None:
    """Raise :class:`CheckpointError` unless the checkpoint was trained for ``spec``
    (``same_rule=False``: for its container and rotation, under any support rule, as a
    fine-tuning start may be)."""
    s = data["setting"]
    mine = setting_of(spec, s["items"])
    keys = ("container_dims", "support_rule", "allow_rotation")
    for key in keys if same_rule else [k for k in keys if k != "support_rule"]:
        if s[key] != mine[key]:
            raise CheckpointError(
                f"{where} was trained for {key} {s[key]}, not {mine[key]} "
                f"(container {s['container_dims']}, {s['support_rule']}, rotation {s['allow_rotation']})"
            )
    # checkpoints written before the margin existed were never trained under stable
    theirs = s.get("stable_margin_ticks", STABLE_MARGIN_TICKS)
    if s["support_rule"] == spec.support_rule == "stable" and theirs != mine["stable_margin_ticks"]:
        raise CheckpointError(
            f"{where} was trained for the stable rule's margin {theirs} ticks, not "
            f"{mine['stable_margin_ticks']} (--stable-margin)"
        )


def build_model(args: dict, container_dims) -> ActorCritic:
    """The :class:`ActorCritic` described by training arguments ``args`` (a dict of
    ``scripts/train_taichi.py``'s ``Args``; keys added later have their old defaults)."""
    grid = args.get("action_mode", "ep") == "grid"
    return ActorCritic(
        container_dims,
        hidden=args["hidden"],
        channels=args["channels"],
        encoder=args.get("encoder", "pool"),
        prior=args.get("prior", 0.0),
        num_actions=args["grid_actions"] if grid else NUM_ACTIONS,
        slot_embedding=not grid,
        prior_rule=args.get("prior_rule", "priority"),
        num_features=args.get("num_features", LEGACY_NUM_FEATURES),
        **{key: args.get(key, default) for key, default in SHAPE_DEFAULTS.items()},
    )


def resolve_checkpoint(name: str) -> Path:
    """``checkpoint:PATH`` -> PATH; ``pretrained:NAME`` -> the file shipped in the package."""
    if name.startswith("checkpoint:"):
        return Path(name.split(":", 1)[1])
    if not name.startswith("pretrained:"):
        raise CheckpointError(f"{name!r}: name a model as checkpoint:PATH or pretrained:NAME")
    key = name.split(":", 1)[1]
    available = sorted(p.stem for p in PRETRAINED_DIR.glob("*.pt")) if PRETRAINED_DIR.is_dir() else []
    path = PRETRAINED_DIR / f"{key}.pt"
    if not path.is_file():
        listed = ", ".join(available) if available else "none are shipped yet"
        raise CheckpointError(f"no pretrained model {key!r} ({listed})")
    return path


# ----------------------------------------------------------------------------- resume, init-from
#: training arguments that fix the model's shape and what its inputs mean (``--init-from``)
MODEL_SHAPE_ARGS = (
    "action_mode",
    "grid_actions",
    "hidden",
    "channels",
    "encoder",
    "prior_rule",
    "patch",
    "num_features",
    "attention",
    "afterstate",
)

#: what a resumable checkpoint (latest.pt) holds besides the agent
TRAINING_STATE = ("optimizer", "normalizer", "env", "next_done", "update", "global_step", "torch_rng")


def check_resumable(data: dict, path, known_args: set[str]) -> None:
    """:class:`CheckpointError` (one line) unless ``data`` (a loaded checkpoint) can continue
    a run exactly: the training state of :data:`TRAINING_STATE`, well typed, a complete reward
    normaliser state, and only arguments in ``known_args``."""
    from .ppo import RewardNormalizer

    missing = [k for k in TRAINING_STATE if k not in data]
    if "optimizer" in missing or "env" in missing:
        raise CheckpointError(
            f"{path} is not a resumable checkpoint (it has no optimizer/env state): resume from "
            "latest.pt, or fine-tune with --init-from"
        )
    if missing:
        raise CheckpointError(f"{path} is not a resumable checkpoint: it has no {', '.join(missing)}")
    for key in ("update", "global_step"):
        if not _is_int(data[key]):
            raise CheckpointError(f"{path} is not a resumable checkpoint: its {key} is {data[key]!r}")
    for key in ("optimizer", "normalizer", "env"):
        if not isinstance(data[key], dict):
            raise CheckpointError(f"{path} is not a resumable checkpoint: its {key} state is not a dict")
    lacking = sorted(set(RewardNormalizer(1, 0.0).state_dict()) - set(data["normalizer"]))
    if lacking:  # RewardNormalizer.load_state_dict would keep its fresh values: no exact resume
        raise CheckpointError(
            f"{path} is not a resumable checkpoint: its normalizer has no {', '.join(lacking)}"
        )
    unknown = sorted(set(data["args"]) - set(known_args))
    if unknown:
        raise CheckpointError(f"{path} has arguments this script does not know: {', '.join(unknown)}")


def init_model_from(model: ActorCritic, name: str, spec, run_args: dict, defaults: dict) -> None:
    """Load the weights of checkpoint ``name`` (``checkpoint:PATH`` / ``pretrained:NAME``)
    into ``model``, a run's model with arguments ``run_args`` (``defaults``: the arguments'
    defaults, for keys an older checkpoint lacks). The checkpoint must be for ``spec``'s
    container and rotation, under any support rule (fine-tuning may move an agent to another
    rule), with the same :data:`MODEL_SHAPE_ARGS`, except that a checkpoint without ``patch``
    may start a run with it (the new layer starts at zero), one with fewer ``num_features`` a
    run that reads more (the new features' weights start at zero) and one with a smaller
    ``hidden`` a wider run (:func:`~tibin.policy.model.widen_state`), and one with fewer
    ``attention`` blocks a run with more (the new blocks start as the identity; not together
    with widening), one without the after-state view (``afterstate``) a run with it (its
    output layer starts at zero; not together with widening), and a grid agent a run with
    another ``grid_actions`` (grid candidates are scored one by one, with no slot embedding: it
    stays zero): either way the first policy is the checkpoint's. :class:`CheckpointError` (one
    line) otherwise."""
    from torch import nn

    from .model import widen_state

    path = resolve_checkpoint(name)
    data = load_checkpoint(path)
    check_setting(data, spec, str(path), same_rule=False)
    mine = run_args
    keys = [k for k in MODEL_SHAPE_ARGS if k != "grid_actions" or mine["action_mode"] == "grid"]
    saved = {**{k: defaults.get(k, SHAPE_DEFAULTS.get(k)) for k in keys}, **data["args"]}
    mine = {**SHAPE_DEFAULTS, **mine}
    add_patch = saved["patch"] == 0 and mine["patch"] > 0
    add_after = saved["afterstate"] == 0 and mine["afterstate"] > 0
    widen = saved["hidden"] < mine["hidden"]  # a narrower model can start a wider one
    add_features = saved["num_features"] < mine["num_features"]
    add_blocks = saved["attention"] < mine["attention"]
    other_k = mine["action_mode"] == "grid" and saved["grid_actions"] != mine["grid_actions"]
    may_differ = {
        "patch": add_patch,
        "hidden": widen,
        "num_features": add_features,
        "attention": add_blocks,
        "grid_actions": other_k,
        "afterstate": add_after,
    }
    for key in keys:
        if saved[key] != mine[key] and not may_differ.get(key, False):
            flag = "--" + key.replace("_", "-")
            raise CheckpointError(
                f"{path} has {flag} {saved[key]}, this run {mine[key]}: --init-from needs the same"
            )
    if (saved.get("prior", 0.0) != 0.0) != (mine["prior"] != 0.0):
        raise CheckpointError(
            f"{path} has --prior {saved.get('prior', 0.0)}, this run {mine['prior']}: "
            "--init-from needs the prior on in both or off in both"
        )
    if add_blocks and widen:
        raise CheckpointError(
            f"{path} has --hidden {saved['hidden']} and --attention {saved['attention']}: widen it "
            "and add attention blocks in two runs"
        )
    state = data["model"]
    if add_blocks:  # the new blocks as this model built them: output layers at zero, the identity
        fresh = model.state_dict()
        state = {
            **state,
            **{
                k: v
                for k, v in fresh.items()
                if k.startswith("attention.") and int(k.split(".")[1]) >= saved["attention"]
            },
        }
    if add_patch:
        nn.init.zeros_(model.patch_in.weight)
        # the new layer at this run's width (zero), which widen_state keeps as it is
        state = {**state, **{f"patch_in.{k}": v for k, v in model.patch_in.state_dict().items()}}
    if add_after:  # the new view as this model built it: its output layer at zero
        if widen:
            raise CheckpointError(
                f"{path} has --hidden {saved['hidden']}: widen it and add --afterstate in two runs"
            )
        state = {**state, **{f"after_in.{k}": v for k, v in model.after_in.state_dict().items()}}
    if add_features:  # the new features' input weights start at zero
        w = state["action_in.weight"]
        state = {
            **state,
            "action_in.weight": torch.cat([w, w.new_zeros(w.shape[0], mine["num_features"] - w.shape[1])], 1),
        }
        if "prior_weights" in state:
            pw = model.prior_weights
            state["prior_weights"] = torch.cat(
                [state["prior_weights"], pw.new_zeros(len(pw) - len(state["prior_weights"]))]
            )
    if widen:
        state = widen_state(state, model)
    if other_k:  # one zero row per candidate (frozen in grid mode), as many as this run has
        if state["slot_embedding"].any():
            raise CheckpointError(f"{path} has a nonzero slot embedding: its grid agent is not one")
        state = {**state, "slot_embedding": torch.zeros_like(model.slot_embedding)}
    load_model_state(model, state, str(path))


def grid_fine_tune_args(name: str, spec, preset: str) -> tuple[dict, dict]:
    """``(run_args, saved)`` of a run that fine-tunes the grid-action agent ``name``
    (``checkpoint:PATH`` / ``pretrained:NAME``) on ``preset`` under ``spec``'s support rule: its
    training arguments with the run's ``support``, ``preset`` and ``init_from``, and the
    checkpoint's own (with :data:`SHAPE_DEFAULTS` for keys an older one lacks), for
    :func:`init_model_from`. A one-line ValueError unless it is a grid agent with masked actions
    (the fine-tuning scripts' candidates and masks)."""
    data = load_checkpoint(resolve_checkpoint(name))
    saved = {**SHAPE_DEFAULTS, **data["args"]}
    if saved.get("action_mode") != "grid" or saved.get("invalid_action") != "mask":
        raise ValueError(
            f"{name} is not a grid-action agent with masked actions "
            "(--action-mode grid --invalid-action mask)"
        )
    return {**saved, "support": spec.support_rule, "preset": preset, "init_from": name}, saved
