"""Loading a file never runs its code, and a damaged or malformed checkpoint is refused.

Each malicious file is a pickle whose ``__reduce__`` would create a marker file; every way tibin
loads a ``.pt`` (item files, ``--policy`` / ``--compare checkpoint:``, ``--resume``,
``--init-from``, the robot runner) must refuse it with one line and leave the marker absent.
"""

from __future__ import annotations

import os
import re
import zipfile
from pathlib import Path

import pytest
import torch
from _train_script import ROOT, tiny_args, train_mod

from tibin.cli import main as cli_main
from tibin.items import FileItemSource, ItemError
from tibin.policy.checkpoint import (
    DIGEST_KEY,
    PRETRAINED_DIR,
    CheckpointError,
    content_digest,
    load_checkpoint,
    save_checkpoint,
)
from tibin.types import ContainerSpec

SPEC = ContainerSpec((10, 10, 10), "partial")


class _Payload:
    """Unpickling this runs ``os.system('touch MARKER')``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


def _evil_items(tmp_path) -> tuple[Path, Path]:
    marker = tmp_path / "items-payload-ran"
    path = tmp_path / "evil_items.pt"
    torch.save([[[1, 2, 3]], _Payload(marker)], path)
    return path, marker


def _evil_checkpoint(tmp_path, name="evil.pt") -> tuple[Path, Path]:
    """A file with the checkpoint format tag and every key, whose setting holds the payload."""
    marker = tmp_path / f"{name}-payload-ran"
    good = load_checkpoint(PRETRAINED_DIR / "zhao2021.pt")
    evil = {**good, "setting": {**good["setting"], "items": _Payload(marker)}}
    evil.pop(DIGEST_KEY)
    path = tmp_path / name
    torch.save(evil, path)
    return path, marker


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_an_evil_item_file_is_refused_and_its_payload_does_not_run(tmp_path, capsys):
    path, marker = _evil_items(tmp_path)
    with pytest.raises(ItemError, match="refused"):
        FileItemSource(path, SPEC)
    assert not marker.exists()
    rc = cli_main(["eval", "--items", str(path), "--container", "10", "10", "10", "--quiet"])
    assert rc == 2 and "refused" in _one_line(capsys.readouterr().err)
    assert not marker.exists()


def test_numpy_item_files_still_load_without_unsafe_unpickling(tmp_path):
    import numpy as np

    torch.save([np.array([[1, 2, 3]]), np.array([[2, 2, 2], [3, 3, 3]], dtype=np.int64)], tmp_path / "a.pt")
    assert FileItemSource(tmp_path / "a.pt", SPEC).sequence(1).tolist() == [[2, 2, 2], [3, 3, 3]]
    torch.save(np.ones((2, 4, 3), dtype=np.float32), tmp_path / "b.pt")
    assert FileItemSource(tmp_path / "b.pt", SPEC).sequence(1).tolist() == [[1, 1, 1]] * 4


def test_an_evil_checkpoint_is_refused_everywhere_and_its_payload_does_not_run(tmp_path, capsys):
    path, marker = _evil_checkpoint(tmp_path)
    ckpt = f"checkpoint:{path}"
    with pytest.raises(CheckpointError, match="could run code"):
        load_checkpoint(path)
    calls = [
        lambda: cli_main(["eval", "--preset", "zhao2021", "--policy", ckpt, "--episodes", "2", "--quiet"]),
        lambda: cli_main(["eval", "--preset", "zhao2021", "--compare", ckpt, "--episodes", "2", "--quiet"]),
        lambda: train_mod.main(["--resume", str(path), "--out-dir", str(tmp_path / "r")]),
        lambda: train_mod.main(
            ["--preset", "zhao2021", "--init-from", ckpt, "--out-dir", str(tmp_path / "i"), "--quiet"]
        ),
    ]
    for call in calls:
        assert call() == 2
        assert "could run code" in _one_line(capsys.readouterr().err)
        assert not marker.exists()


def test_the_robot_runner_refuses_an_evil_checkpoint(tmp_path, capsys):
    pytest.importorskip("mani_skill")
    from _runner_script import load_runner

    runner = load_runner()
    path, marker = _evil_checkpoint(tmp_path)
    argv = [
        "--policy",
        f"checkpoint:{path}",
        "--preset",
        "zhao2021",
        "--boxes",
        "1",
        "--out",
        str(tmp_path / "o"),
    ]
    assert runner.main(argv) == 2
    assert "could run code" in _one_line(capsys.readouterr().err)
    assert not marker.exists()


def test_no_unsafe_unpickling_in_the_tree():
    pattern = re.compile(r"weights_only\s*=\s*False|pickle\.loads?\(|allow_pickle\s*=\s*True|dill\.load")
    hits = []
    for folder in ("tibin", "scripts", "benchmarks"):
        for path in (ROOT / folder).rglob("*.py"):
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if pattern.search(line):
                    hits.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not hits, "\n".join(hits)


def test_every_checkpoint_tibin_writes_loads_with_weights_only_and_carries_its_hash(tmp_path):
    train_mod.train(tiny_args(tmp_path, total_timesteps=16 * 8 * 2, eval_interval=1, eval_episodes=2))
    run = tmp_path / "ppo-1"
    files = [run / "latest.pt", run / "final.pt", run / "best.pt", *sorted(PRETRAINED_DIR.glob("*.pt"))]
    for path in files:
        data = torch.load(path, map_location="cpu", weights_only=True)
        assert data[DIGEST_KEY] == content_digest(data), path
        load_checkpoint(path)


def _flip_inside_a_tensor(src: Path, dst: Path, count: int = 64) -> None:
    """Flip ``count`` bytes inside the first tensor record of the zip (not its headers)."""
    raw = bytearray(src.read_bytes())
    with zipfile.ZipFile(src) as z:
        info = next(i for i in z.infolist() if "/data/" in i.filename and i.file_size >= count)
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    for k in range(count):
        raw[start + k] ^= 0x40
    dst.write_bytes(bytes(raw))


def test_flipped_bytes_and_a_wrong_hash_are_refused(tmp_path):
    src = PRETRAINED_DIR / "zhao2021.pt"
    _flip_inside_a_tensor(src, tmp_path / "flipped.pt")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(tmp_path / "flipped.pt")
    # a payload changed after its hash was computed (CRCs fine, content not)
    data = load_checkpoint(src)
    name = next(iter(data["model"]))
    data["model"][name] = data["model"][name] + 1.0
    torch.save(data, tmp_path / "edited.pt")
    with pytest.raises(CheckpointError, match="does not match its sha256"):
        load_checkpoint(tmp_path / "edited.pt")
    # a hash of the changed content makes it a valid (other) checkpoint again
    save_checkpoint(tmp_path / "resaved.pt", data)
    assert torch.equal(load_checkpoint(tmp_path / "resaved.pt")["model"][name], data["model"][name])


def test_nan_weights_are_refused(tmp_path, capsys):
    data = load_checkpoint(PRETRAINED_DIR / "zhao2021.pt")
    name = next(k for k, v in data["model"].items() if v.is_floating_point())
    data["model"][name] = data["model"][name].clone()
    data["model"][name].view(-1)[0] = float("nan")
    save_checkpoint(tmp_path / "nan.pt", data)
    with pytest.raises(CheckpointError, match="NaN or infinite"):
        load_checkpoint(tmp_path / "nan.pt")
    rc = cli_main(
        ["eval", "--preset", "zhao2021", "--policy", f"checkpoint:{tmp_path / 'nan.pt'}", "--quiet"]
    )
    assert rc == 2 and "NaN" in _one_line(capsys.readouterr().err)


def _drop(data: dict, path: tuple[str, ...]) -> dict:
    out = {**data, path[0]: data[path[0]]}
    if len(path) == 1:
        del out[path[0]]
    else:
        out[path[0]] = _drop(data[path[0]], path[1:])
    return out


@pytest.mark.parametrize(
    "missing",
    [
        ("setting",),
        ("args",),
        ("model",),
        ("setting", "container_dims"),
        ("setting", "support_rule"),
        ("args", "hidden"),
        ("args", "invalid_action"),
    ],
)
def test_a_checkpoint_missing_a_key_is_one_line(tmp_path, capsys, missing):
    data = load_checkpoint(PRETRAINED_DIR / "zhao2021.pt")
    save_checkpoint(tmp_path / "m.pt", _drop(data, missing))
    with pytest.raises(CheckpointError, match="not a valid tibin checkpoint"):
        load_checkpoint(tmp_path / "m.pt")
    rc = cli_main(["eval", "--preset", "zhao2021", "--policy", f"checkpoint:{tmp_path / 'm.pt'}", "--quiet"])
    assert rc == 2 and repr(missing[-1]) in _one_line(capsys.readouterr().err)
