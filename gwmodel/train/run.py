"""The run folder: ``config.json``, ``run.json``, ``metrics.jsonl``, TensorBoard events, and the resume rules.

    config.json     the resolved config (gwmodel.config.to_dict; usable again as --config FILE)
    run.json        the run's identity: stage, total steps, global batch, data, init, seed
    metrics.jsonl   one JSON object per logged step (step is 1-based)
    skipped_clips.jsonl  one JSON object per corrupt clip the loader skipped (step, shard, tar member, clip,
                    frame, reason; gwmodel.train.trainer)
    events.*        TensorBoard scalars, only when the tensorboard package is installed
    ckpt-<step>/    checkpoints (gwmodel.train.checkpoint); latest names the newest
    data/           the stage's subset datasets and mix (gwmodel.train.data), when the stage filters clips
"""

from __future__ import annotations

import json
from pathlib import Path

from gwdata.atomic import write_bytes_atomic, write_json_atomic
from gwdata.errors import GwdataError

from .checkpoint import LATEST, checkpoints

CONFIG = "config.json"
RUN = "run.json"
METRICS = "metrics.jsonl"
SKIPPED = "skipped_clips.jsonl"
# config fields that only steer bookkeeping (or are checked through the global batch): a resume may change them
RESUMABLE_FIELDS = {"train": ("log_every", "ckpt_every", "keep_last", "batch_size", "grad_accum")}


def holds_run(out) -> bool:
    out = Path(out)
    return (out / RUN).is_file() or (out / LATEST).is_file() or bool(checkpoints(out))


def schedule_config(cfg_dict: dict) -> dict:
    """The part of a config dict that fixes what is trained: all of it but :data:`RESUMABLE_FIELDS`."""
    d = json.loads(json.dumps(cfg_dict))
    for sec, keys in RESUMABLE_FIELDS.items():
        for k in keys:
            d.get(sec, {}).pop(k, None)
    return d


def identity(stage: str, steps: int, cfg_dict: dict, global_batch: int) -> dict:
    return {"stage": stage, "steps": int(steps), "global_batch": int(global_batch),
            "schedule_config": schedule_config(cfg_dict)}


def _diff(a, b, prefix="") -> list:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]} {json.dumps(b)} -> {json.dumps(a)}"]


def check_resume(saved: dict, now: dict, where) -> None:
    """Refuse a resume whose stage, total steps, global batch or config differs from the saved run."""
    if saved.get("stage") != now["stage"]:
        raise GwdataError(f"--resume: this run trains stage {saved.get('stage')}, not {now['stage']}; "
                          "choose another --out for a new stage", where)
    if saved.get("steps") != now["steps"]:
        raise GwdataError(f"--resume: this run has {saved.get('steps')} steps, not {now['steps']} (the learning-rate"
                          " schedule would change); resume with the same --steps", where)
    if saved.get("global_batch") != now["global_batch"]:
        raise GwdataError(f"--resume: this run's global batch is {saved.get('global_batch')}, not "
                          f"{now['global_batch']}; keep batch-size x world size x grad-accum equal", where)
    diff = _diff(now["schedule_config"], saved.get("schedule_config") or {})
    if diff:
        more = f" (+{len(diff) - 3} more)" if len(diff) > 3 else ""
        raise GwdataError(f"--resume with another config ({'; '.join(diff[:3])}{more}) would change the schedule; "
                          "resume with the run's config.json or choose another --out", where)


def write_run_files(out, cfg_dict: dict, run_info: dict) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / CONFIG, cfg_dict)
    write_json_atomic(out / RUN, run_info)


def read_run_info(out) -> dict:
    p = Path(out) / RUN
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise GwdataError(f"run.json cannot be read ({e})", p) from None


class MetricsLog:
    """Appends one JSON line per logged step to ``metrics.jsonl`` (or ``name``), flushed line by line.

    ``truncate_after(step)`` (on resume) drops every line of a later step, so each step appears once.
    """

    def __init__(self, out, enabled: bool = True, tensorboard: bool = True, name: str = METRICS):
        self.path = Path(out) / name
        self.enabled = enabled
        self._f = None
        self.tb = None
        if enabled and tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter  # needs the optional tensorboard package
            except ImportError:
                SummaryWriter = None
            if SummaryWriter is not None:
                self.tb = SummaryWriter(log_dir=str(out))

    def truncate_after(self, step: int) -> int:
        """Keep lines with ``step <= step``; returns how many were dropped."""
        if not self.enabled or not self.path.exists():
            return 0
        kept, dropped = [], 0
        for line in self.path.read_text().splitlines():
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except ValueError:  # a line cut by a kill mid-write
                dropped += 1
                continue
            if int(rec.get("step", 0)) <= step:
                kept.append(line)
            else:
                dropped += 1
        if dropped:
            write_bytes_atomic(self.path, "".join(f"{x}\n" for x in kept).encode())
        return dropped

    def write(self, record: dict) -> None:
        if not self.enabled:
            return
        if self._f is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "a")
        self._f.write(json.dumps(record, allow_nan=True) + "\n")
        self._f.flush()
        if self.tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "step":
                    self.tb.add_scalar(k, v, record["step"])

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
        if self.tb is not None:
            self.tb.close()
            self.tb = None
