"""ForeSight training under torch.distributed: 2 CPU processes (gloo) of DistributedDataParallel."""

from __future__ import annotations

import hashlib
import json
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from fsbench.errors import ConfigError
from fsbench.io.parquet import read_table
from fsbench.models.foresight.data import SceneStreams
from fsbench.models.foresight.train import TrainConfig, train
from tests.models.foresight.test_train import P, tiny_config, world  # noqa: F401 (the fixture)

pytestmark = pytest.mark.slow

# 2 scenes x 6 samples in 6 clips of 2 over 4 slots: rank 1 (slots 2, 3) idles at the end of each epoch
DDP_TRAIN = TrainConfig(epochs=2, batch=4, seq_split=3, lr=2e-3, warmup_steps=2, seed=3, max_boxes=P)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _digest(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _worker(rank: int, size: int, port: int, args: tuple[Path, Path, Path], out: Path, mode: str) -> None:
    """One rank. mode 'straight': torchrun's environment, ``train`` joins and leaves the group itself;
    'resume': the group is joined here, ``train`` runs to epoch 1 then resumes to the end."""
    import os

    import torch.distributed as dist

    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(size),
                      LOCAL_RANK=str(rank))
    work, det, anchors = args
    if mode == "straight":
        res = train(work, det, anchors, tiny_config(0.1), DDP_TRAIN, out / "m", progress=False)
        assert not dist.is_initialized()
    else:
        dist.init_process_group("gloo")
        part = train(work, det, anchors, tiny_config(0.1), DDP_TRAIN, out / "m", progress=False, stop_after_epoch=1)
        (out / f"part{rank}.json").write_text(json.dumps({"steps": part.steps}))
        res = train(work, det, anchors, tiny_config(0.1), DDP_TRAIN, out / "m", progress=False, resume=True)
        dist.destroy_process_group()
    (out / f"rank{rank}.json").write_text(json.dumps({"steps": res.steps, "digest": _digest(res.model)}))


def _spawn(world_args: tuple[Path, Path, Path], out: Path, mode: str) -> list[dict]:
    out.mkdir(parents=True)
    mp.spawn(_worker, args=(2, _free_port(), world_args, out, mode), nprocs=2, join=True)
    return [json.loads((out / f"rank{r}.json").read_text()) for r in range(2)]


def test_two_processes_train_in_sync_and_resume(world, tmp_path) -> None:  # noqa: F811
    work, det, anchors = world
    straight = _spawn(world, tmp_path / "s", "straight")
    s = SceneStreams(work, det, max_boxes=P)
    scheds = [s.schedule(DDP_TRAIN.batch, DDP_TRAIN.seq_split, DDP_TRAIN.seed, e) for e in range(2)]
    steps = [len(x.sample) for x in scheds]
    assert all((x.sample[:, 2:] < 0).all(1).any() for x in scheds)  # a step where rank 1 has no active slot
    assert straight[0]["steps"] == straight[1]["steps"] == sum(steps)
    assert straight[0]["digest"] == straight[1]["digest"]  # DDP kept both ranks' weights equal
    folder = tmp_path / "s" / "m"
    table = read_table(folder / "losses.parquet").to_pandas()
    assert list(table["step"]) == list(range(sum(steps)))
    assert list(table["epoch"]) == [0] * steps[0] + [1] * steps[1]
    assert np.isfinite(table["total"]).all() and (table["total"] > 0).all()
    meta = json.loads((folder / "checkpoint" / "meta.json").read_text())
    assert meta["world_size"] == 2 and meta["step"] == sum(steps) and meta["epoch"] == 2
    names = sorted(p.name for p in folder.iterdir())  # checkpoint -> its one published version
    assert [n for n in names if not n.startswith(".")] == ["checkpoint", "losses.parquet", "losses.png"]
    assert len(names) == 4
    from safetensors.torch import load_file

    rng = load_file(folder / "checkpoint" / "rng.safetensors")
    assert {"cpu", "cpu.rank0", "cpu.rank1"} <= set(rng) and not torch.equal(rng["cpu.rank0"], rng["cpu.rank1"])

    resumed = _spawn(world, tmp_path / "r", "resume")
    part = json.loads((tmp_path / "r" / "part0.json").read_text())
    assert part["steps"] == steps[0]
    assert resumed[0]["digest"] == resumed[1]["digest"] == straight[0]["digest"]  # deterministic for W = 2
    again = read_table(tmp_path / "r" / "m" / "losses.parquet").to_pandas()
    assert again.equals(table)

    # the checkpoint of 2 processes is not resumed by 1
    with pytest.raises(ConfigError, match="2 processes"):
        train(work, det, anchors, tiny_config(0.1), DDP_TRAIN, folder, progress=False, resume=True)


def test_world_size_must_divide_the_batch(world, tmp_path, monkeypatch) -> None:  # noqa: F811
    work, det, anchors = world
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ConfigError, match="multiple of 2"):
        train(work, det, anchors, tiny_config(), TrainConfig(epochs=1, batch=3, max_boxes=P), tmp_path / "m",
              progress=False)


def test_cuda_refused_without_a_gpu(world, tmp_path) -> None:  # noqa: F811
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    work, det, anchors = world
    with pytest.raises(ConfigError, match="no CUDA device"):
        train(work, det, anchors, tiny_config(), TrainConfig(epochs=1, batch=2, max_boxes=P, device="cuda"),
              tmp_path / "m", progress=False)
