"""The training run: checks, start-up plan, initialisation, the step loop, checkpoints and exit codes.

:func:`train` does what ``gwdata train`` does and returns its exit code (0 done, 1 stopped by errors or bad steps,
130 interrupted after its checkpoint); bad input raises :class:`gwdata.errors.GwdataError` before any compute
(the command prints it as one line and exits 2).

One optimiser step on each rank reads ``grad_accum`` batches of ``batch_size`` clips (every rank its slice of
the same global batches, :class:`gwdata.mix.MixDataset`), so a step sees ``batch_size x world_size x grad_accum``
clips. Each micro-batch's loss (a mean over its clips) is weighted by its share of the step's clips, so the
step's gradient is the clip-weighted mean over the whole global batch for any split into ranks and micro-batches
(epoch-tail batches are smaller; the mixer's padding clips weigh 0). A step whose loss or gradient norm is not
finite on any rank is skipped on every rank: nothing is written into the weights or the optimiser, the step still
counts toward ``--steps`` and its batches stay consumed; three in a row stop the run with the clips' keys.

A clip that fails its CRC32 check or decode is skipped, not fatal (:class:`gwdata.mix.MixDataset`'s
``skip_corrupt``): its slot is weighted 0 like the mixer's padding, and the step's clip count that scales the loss
is summed over the ranks after loading (only the rank that read the clip knows), so the schedule, every other
clip and the resume state are unchanged. Each skip is one console line and a record in ``skipped_clips.jsonl``;
the count is in metrics.jsonl, the checkpoint state and the final line. More skips than ``max_bad_clips`` (default
the larger of 10 and 0.1 % of the clips read) stop the run with exit code 1.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import torch

from gwdata.errors import GwdataError

from . import checkpoint as ckpt
from . import distributed as dd
from .data import PLANNING_STAGES, TrainData, data_lines, resolve_data
from .freeze import freeze_line, freeze_parameters, resolve_freeze
from .optim import build_optimizer, stage_lr, stage_steps
from .run import (LATEST, SKIPPED, MetricsLog, check_resume, holds_run, identity, read_run_info,
                  write_run_files)

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
MAX_BAD_STEPS = 3
BAD_CLIPS_MIN, BAD_CLIPS_FRACTION = 10, 0.001  # the default corrupt-clip budget: max(10, 0.1 % of clips read)
WORLD_STAGES = ("2-world", "3")


@dataclass
class TrainSpec:
    """Everything ``gwdata train`` was asked (the config already holds --steps/--batch-size/--lr/... and --set).

    ``hooks`` (Python use and tests): {"batch": fn(step, micro, batch) -> batch or None, called on each collated
    CPU batch before the forward; "step": fn(record), called on rank 0 after every step with its metrics;
    "end": fn(model, rank), called on every rank when the loop ends}.
    """

    data: str
    stage: str
    cfg: object
    out: Path
    config_name: str = "tiny"
    init: tuple = ()
    pretrained: Optional[str] = None
    cameras: Optional[list] = None
    resume: bool = False
    workers: int = 0
    seed: int = 0
    progress: bool = True
    max_bad_clips: Optional[int] = None  # corrupt clips a run may skip (None: max(10, 0.1 % of the clips read))
    hooks: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------------------------
# checks before any compute


def _check_spec(spec: TrainSpec, info: dd.DistInfo):
    """Everything that can be refused without building the model; returns (data, total_steps, ident, resume_ck)."""
    cfg, stage, out = spec.cfg, spec.stage, Path(spec.out)
    if stage in WORLD_STAGES and not cfg.world.enabled:
        raise GwdataError(f"stage {stage} trains the world model, but the config has world.enabled = false")
    if stage in PLANNING_STAGES and not cfg.action.enabled:
        raise GwdataError(f"stage {stage} trains the planner, but the config has action.enabled = false")
    inits = list(spec.init or ())
    if stage == "3" and len(inits) not in (0, 2):
        raise GwdataError("stage 3 takes two checkpoints: --init WORLD_RUN --init PLAN_RUN (the 2-world and 2-plan "
                          f"runs), got {len(inits)}")
    if stage != "3" and len(inits) > 1:
        raise GwdataError(f"stage {stage} takes at most one --init checkpoint, got {len(inits)}")
    if spec.pretrained is not None:
        if stage != "1":
            raise GwdataError(f"--pretrained (an official StreamVGGT/VGGT checkpoint) starts stage 1; stage {stage} "
                              "starts from --init")
        if inits:
            raise GwdataError("give --pretrained or --init, not both")
        if not Path(spec.pretrained).is_file():
            raise GwdataError("--pretrained file does not exist", spec.pretrained)
    for p in inits:
        ckpt.resolve_checkpoint(p)
    if not spec.resume and ((out / LATEST).is_file() or ckpt.checkpoints(out)):
        # a folder whose run wrote no checkpoint yet (stopped at step 0) starts again without --resume
        raise GwdataError("--out already holds a run with checkpoints; add --resume to continue it, or choose "
                          "another --out", out)
    if spec.resume and not holds_run(out):
        raise GwdataError("--resume: no run to resume in this folder (no run.json or checkpoint)", out)

    data = resolve_data(spec.data, stage, out, cameras=spec.cameras, seed=spec.seed, write=False)
    H, W = data.image_hw
    p = cfg.backbone.patch_size
    if H % p or W % p:
        raise GwdataError(f"clips are {W}x{H}, not a multiple of the model's patch size {p}; reconvert with "
                          f"gwdata convert --size {max(p, W // p * p)}x{max(p, H // p * p)}", data.given)
    total = stage_steps(cfg, stage)
    gb = cfg.train.batch_size * info.world_size * cfg.train.grad_accum
    from gwmodel.config import to_dict

    ident = identity(stage, total, to_dict(cfg), gb)
    resume_ck = None
    if spec.resume:
        saved = read_run_info(out)
        check_resume(saved.get("identity", {}), ident, out / "run.json")
        if (out / LATEST).is_file() or ckpt.checkpoints(out):
            resume_ck = ckpt.resolve_checkpoint(out)
    return data, total, ident, resume_ck


# ----------------------------------------------------------------------------------------------------------------
# small helpers


def _to_device(batch, device):
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: (v if k == "meta" else _to_device(v, device)) for k, v in batch.items()}
    if isinstance(batch, list):
        return [_to_device(v, device) for v in batch]
    return batch


def _to_float(out):
    if isinstance(out, torch.Tensor):
        return out.float() if out.is_floating_point() else out
    if isinstance(out, dict):
        return {k: _to_float(v) for k, v in out.items()}
    if isinstance(out, (list, tuple)):
        return type(out)(_to_float(v) for v in out)
    return out


def _finite_or_none(x):
    return float(x) if x is not None and math.isfinite(float(x)) else None


class _Stream:
    """Endless batches over the epochs of a MixDataset; reports the global clips each handed-out batch holds."""

    def __init__(self, ds, workers: int):
        self.ds = ds
        self.loader = ds.dataloader(num_workers=workers)
        self._it = None

    def next(self):
        """(batch, global clips of its global batch: whole G, a tail's size)."""
        while True:
            before = (self.ds.epoch, self.ds.consumed_samples)
            if self._it is None:
                self._it = iter(self.loader)
            try:
                batch = next(self._it)
            except StopIteration:
                self._it = None
                continue
            e, c = self.ds.epoch, self.ds.consumed_samples
            return batch, (c - before[1] if e == before[0] else c)

    def state_dict(self) -> dict:
        return self.ds.state_dict()


class _Progress:
    def __init__(self, enabled: bool, total: int, initial: int):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, file=sys.stderr,
                            desc="train")

    def update(self, step: int, loss, clips_per_s: float):
        if self.bar is not None:
            self.bar.set_postfix_str(f"loss {loss:.4g} | {clips_per_s:.2f} clips/s" if loss is not None
                                     else f"loss n/a | {clips_per_s:.2f} clips/s", refresh=False)
            self.bar.update(step - self.bar.n)

    def close(self):
        if self.bar is not None:
            self.bar.close()


class _Signals:
    """SIGINT/SIGTERM set a stop request (the run checkpoints after the current step); a second one aborts."""

    def __init__(self):
        self.signum = None
        self._old = {}

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[s] = signal.signal(s, self._handle)
            except ValueError:  # not the main thread: no handlers (the caller stops the run)
                pass
        return self

    def _handle(self, signum, frame):
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


# ----------------------------------------------------------------------------------------------------------------


def train(spec: TrainSpec, echo: Callable = print) -> int:
    """Run (or resume) one stage; returns the exit code. See the module docstring."""
    info = dd.init_distributed()
    try:
        return _train(spec, info, echo)
    finally:
        dd.shutdown()


def _train(spec: TrainSpec, info: dd.DistInfo, echo: Callable) -> int:
    import gwmodel
    from gwmodel.config import to_dict
    from gwmodel.losses import compute_losses

    say = echo if info.is_main else (lambda *a, **k: None)
    cfg, stage, out = spec.cfg, spec.stage, Path(spec.out)
    data, total, ident, resume_ck = _check_spec(spec, info)
    state = ckpt.load_state(resume_ck) if resume_ck is not None else None
    start = int(state["step"]) if state is not None else 0
    if state is not None and start >= total:
        say(f"run already finished: {resume_ck.name} is step {start} of {total}; nothing to do")
        return EXIT_OK

    # --- model and its initialisation (before anything is written: a checkpoint that does not fit is bad input)
    dd.seed_everything(spec.seed)  # the same initial weights on every rank
    model = gwmodel.build_model(cfg)
    init_lines = []
    if state is None:
        if stage == "3" and spec.init:
            from .initialise import load_stage3
            init_lines = load_stage3(model, spec.init[0], spec.init[1], cfg.train.stage3_backbone)
        elif spec.init:
            from .initialise import load_init
            init_lines = load_init(model, spec.init[0])
        elif spec.pretrained:
            from .initialise import load_pretrained
            init_lines = load_pretrained(model, spec.pretrained)
        else:
            hint = {"1": "--pretrained OFFICIAL.pth", "2-world": "--init STAGE1_RUN", "2-plan": "--init STAGE1_RUN",
                    "3": "--init WORLD_RUN --init PLAN_RUN"}[stage]
            init_lines = [f"init: training from scratch (random weights; the paper's recipe starts from {hint})"]
    else:
        model.load_state_dict(ckpt.load_tensors(resume_ck), strict=True)
        init_lines = [f"resume: from {resume_ck} (step {start} of {total})"]
        if spec.init or spec.pretrained:
            init_lines.append("  --init/--pretrained are ignored on --resume (the weights come from the checkpoint)")

    if state is not None:
        frozen = bool(state.get("frozen", False))
    else:
        init_frozen = [ckpt.load_state(ckpt.resolve_checkpoint(p)).get("frozen", False) for p in spec.init or ()]
        frozen = resolve_freeze(cfg.train.freeze, spec.pretrained is not None, init_frozen)
    init_lines.append(freeze_line(frozen, freeze_parameters(model) if frozen else [], model))

    # --- the run folder and the stage's data (rank 0 writes, the others wait) --------------------------------
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        gone = ckpt.remove_stale_temps(out)
        if gone:
            say(f"removed {len(gone)} unfinished checkpoint folder(s) of a killed run: {', '.join(gone)}")
        data = resolve_data(spec.data, stage, out, cameras=spec.cameras, seed=spec.seed, write=True)
        if state is None:
            run_info = {"identity": ident, "data": str(Path(spec.data).absolute()), "mix": str(data.mix_path),
                        "config": spec.config_name, "init": [str(p) for p in spec.init or ()],
                        "pretrained": spec.pretrained, "seed": spec.seed, "cameras": spec.cameras,
                        "world_size": info.world_size}
            write_run_files(out, to_dict(cfg), run_info)
    dd.barrier(info)

    from gwdata.mix import MixDataset

    ds = MixDataset(data.mix_path, batch_size=cfg.train.batch_size, rank=info.rank, world_size=info.world_size,
                    skip_corrupt=True)
    if state is not None:
        try:
            ds.load_state_dict(state["loader"])
        except ValueError as e:
            raise GwdataError(f"--resume: {e}; the training data changed since this run started", data.mix_path) \
                from None

    model.to(info.device)
    model.train()
    opt, sched = build_optimizer(model, cfg, stage)
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        rngs = state.get("rng") or []
        dd.set_rng_state(rngs[info.rank]) if info.rank < len(rngs) else dd.seed_everything(spec.seed + info.rank)
    else:
        dd.seed_everything(spec.seed + info.rank)

    net = model
    if info.distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        # modules a stage does not use (the world model in 2-plan, the planner in 2-world) get no gradient
        net = DDP(model, device_ids=[info.device.index] if info.device.type == "cuda" else None,
                  find_unused_parameters=True)
    cuda = info.device.type == "cuda"
    autocast = (lambda: torch.autocast("cuda", dtype=torch.bfloat16)) if cuda else nullcontext

    # --- the plan ---------------------------------------------------------------------------------------------
    B, A, Wd = cfg.train.batch_size, cfg.train.grad_accum, info.world_size
    G = B * Wd * A
    n_params = sum(p.numel() for p in model.parameters())
    peak = stage_lr(cfg, stage)
    o = cfg.optim
    say(f"gwdata train: stage {stage} ({cfg.variant}, config {spec.config_name}, {n_params / 1e6:.2f}M parameters) "
        f"-> {out}")
    for line in data_lines(data, stage):
        say(line)
    for line in ds.plan_lines():
        say(f"  {line}")
    say(f"batch: {B} clips per rank x {Wd} rank{'s' if Wd > 1 else ''} x {A} accumulation "
        f"step{'s' if A > 1 else ''} = global batch {G}")
    say(f"steps: {total} ({total * G} clips, {total * G / ds.mix.epoch_clips:.2f} epochs of {ds.mix.epoch_clips})"
        + (f", resuming after step {start}" if start else ""))
    warm = min(o.warmup_steps, max(total - 1, 0))
    say(f"optimiser: AdamW lr {peak:g} (warmup {warm} step{'s' if warm != 1 else ''}, cosine to "
        f"{peak * o.min_lr_ratio:g}), weight decay {o.weight_decay:g}, betas {tuple(o.betas)}, grad clip "
        f"{o.grad_clip:g}; {'bf16 autocast' if cuda else 'fp32'} on {info.device.type}"
        + (" (camera/depth/point heads in fp32)" if cuda and cfg.heads.fp32 else "")
        + (", gradient checkpointing" if cfg.backbone.grad_checkpointing else ""))
    for line in init_lines:
        say(line)

    # --- the loop ---------------------------------------------------------------------------------------------
    log = MetricsLog(out, enabled=info.is_main)
    if info.is_main and start:
        dropped = log.truncate_after(start)
        if dropped:
            say(f"metrics.jsonl: dropped {dropped} line(s) logged after step {start}")
    elif info.is_main:
        log.truncate_after(0)
    skips = MetricsLog(out, enabled=info.is_main, tensorboard=False, name=SKIPPED)
    skips.truncate_after(start)
    corrupt = int(state.get("corrupt_clips", 0)) if state is not None else 0
    stream = _Stream(ds, spec.workers)
    params = [p for p in model.parameters() if p.requires_grad]
    want_scores = stage in PLANNING_STAGES
    if want_scores:
        from gwmodel.score_targets import score_targets
    bad_streak = int(state.get("bad_streak", 0)) if state is not None else 0
    bad_log = []
    hook_batch, hook_step = spec.hooks.get("batch"), spec.hooks.get("step")
    progress = _Progress(spec.progress and info.is_main, total, start)
    keep_last = cfg.train.keep_last

    def save(step_done: int, snap=None):
        # snap: (loader state, RNG state, corrupt clips) taken when step ``step_done`` was complete (after an error
        # mid-step)
        rngs = [snap[1]] if snap is not None else dd.gather_objects(info, dd.rng_state())
        if info.is_main:
            st = {"format": ckpt.STATE_FORMAT, "step": step_done, "stage": stage, "config": to_dict(cfg),
                  "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "rng": rngs,
                  "loader": snap[0] if snap is not None else stream.state_dict(), "world_size": Wd,
                  "global_batch": G, "bad_streak": bad_streak,
                  "corrupt_clips": snap[2] if snap is not None else corrupt, "run": ident, "frozen": frozen}
            ckpt.write_checkpoint(out, step_done, ckpt.model_state(model), st, keep_last)
        dd.barrier(info)

    code = EXIT_OK
    step = start
    with _Signals() as signals:
        try:
            while step < total:
                snap = (stream.state_dict(), dd.rng_state(), corrupt)
                t0 = time.perf_counter()
                batches, n_global = [], 0
                for a in range(A):
                    b, n = stream.next()
                    if hook_batch is not None:
                        b = hook_batch(step + 1, a, b) or b
                    batches.append(b)
                    n_global += n
                t_data = time.perf_counter() - t0
                # corrupt clips the loader skipped: only the rank that read one knows, so the step's clip count
                # (what scales every micro-batch's loss) is summed over the ranks before any backward
                mine = [m["mix_skipped"] for b in batches for m in b["meta"] if "mix_skipped" in m]
                lost, n_skip = dd.all_sum(info, [sum(1 for r in mine if not r["padding"]), len(mine)])
                n_clips = n_global - int(lost)
                if n_skip:
                    corrupt += int(n_skip)
                    for rec in [r for rs in dd.gather_objects(info, mine) for r in rs]:
                        say(f"step {step + 1}: skipped a corrupt clip: {rec['line']}")
                        skips.write({"step": step + 1, **{k: v for k, v in rec.items() if k != "line"}})
                    budget = spec.max_bad_clips if spec.max_bad_clips is not None else \
                        max(BAD_CLIPS_MIN, math.ceil(BAD_CLIPS_FRACTION * (step + 1) * G))
                    if corrupt > budget:
                        progress.close()
                        rule = "--max-bad-clips" if spec.max_bad_clips is not None else \
                            f"the larger of {BAD_CLIPS_MIN} and 0.1 % of the clips read; see --max-bad-clips"
                        say(f"stopped at step {step} of {total}: {corrupt} corrupt clip{'s' if corrupt != 1 else ''} "
                            f"skipped, over the budget of {budget} ({rule}); they are listed in {out / SKIPPED}; "
                            "check the data with gwdata manifest verify")
                        code = EXIT_FAILED
                        break
                sums, bad_keys = {}, []
                for a, batch in enumerate(batches):
                    keys = [m["key"] for m in batch["meta"]]
                    real = sum(1 for m in batch["meta"] if not m.get("mix_padding", False))
                    scale = real * Wd / max(n_clips, 1)
                    ctx = net.no_sync() if (info.distributed and a < A - 1) else nullcontext()
                    with ctx:
                        dev = _to_device(batch, info.device)
                        with autocast():
                            res_out = net(dev, stage)
                        res_out = _to_float(res_out)
                        targets = None
                        if want_scores:
                            proposals = res_out["trajectory"].detach().cpu()
                            targets = torch.as_tensor(score_targets(proposals, batch)["score"], dtype=torch.float32)
                        res = compute_losses(res_out, dev, cfg, stage, score_targets=targets)
                        finite = bool(torch.isfinite(res.total.detach()))
                        if not finite:
                            bad_keys.extend(keys)
                        # a non-finite loss is still back-propagated, so every rank's gradient all-reduce runs in
                        # step; the step is then skipped on every rank and its gradients are discarded
                        (res.total * scale).backward()
                    # (clip-weighted sum, clips) per logged value; every rank has the same names, so the
                    # cross-rank reduction lines up (a padding-only batch adds zeros)
                    for k, v in [("loss", res.total.detach())] + [(f"loss/{t}", x.detach())
                                                                    for t, x in res.terms.items()]:
                        s0, c0 = sums.get(k, (0.0, 0))
                        sums[k] = (s0 + (float(v) * real if real else 0.0), c0 + real)
                    for k, v in res.errors.items():
                        ok = bool(real) and math.isfinite(v)
                        s0, c0 = sums.get(k, (0.0, 0))
                        sums[k] = (s0 + (v * real if ok else 0.0), c0 + (real if ok else 0))
                flags = dd.all_max(info, [1.0 if bad_keys else 0.0, 1.0 if signals.signum is not None else 0.0])
                bad, stop = flags[0] > 0, flags[1] > 0
                grad_norm = None
                if not bad:
                    max_norm = cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else float("inf")
                    grad_norm = float(torch.nn.utils.clip_grad_norm_(params, max_norm))
                    bad = not math.isfinite(grad_norm)
                lr = sched.lr
                if not bad:
                    if n_clips > 0:  # a step whose every clip was skipped as corrupt has nothing to learn from
                        opt.step()
                    bad_streak = 0
                else:
                    bad_streak += 1
                opt.zero_grad(set_to_none=True)
                sched.step()
                step += 1
                dt = time.perf_counter() - t0

                # --- metrics (every rank joins the reductions of a logged step) --------------------------------
                log_now = bad or n_skip or step % cfg.train.log_every == 0 or step == total or stop
                record = None
                if log_now or hook_step is not None:
                    names = sorted(sums)
                    vals, cnts = [sums[k][0] for k in names], [sums[k][1] for k in names]
                    if info.distributed and log_now:
                        red = dd.all_mean(info, vals + cnts)
                        vals, cnts = red[:len(names)], red[len(names):]
                    record = {"step": step}
                    for k, v, c in zip(names, vals, cnts):
                        record[k] = _finite_or_none(v / c) if c else None
                    record.update({"lr": lr, "grad_norm": _finite_or_none(grad_norm), "clips_per_s": n_global / dt,
                                   "data_wait": t_data / dt, "epoch": ds.epoch, "skipped": bool(bad),
                                   "corrupt_clips": int(n_skip), "corrupt_clips_total": corrupt})
                if bad:
                    everyone = [k for ks in dd.gather_objects(info, bad_keys) for k in ks]
                    record["bad_keys"] = everyone
                    bad_log.append((step, everyone))
                    say(f"step {step}: non-finite {'loss' if everyone else 'gradient norm'}, step skipped"
                        + (f" (clips: {', '.join(everyone[:8])}{' ...' if len(everyone) > 8 else ''})"
                           if everyone else ""))
                if info.is_main and record is not None:
                    if log_now:
                        log.write(record)
                    if hook_step is not None:
                        hook_step(dict(record))
                progress.update(step, record.get("loss") if record else None, n_global / dt)

                if bad_streak >= MAX_BAD_STEPS:
                    save(step)
                    keys = sorted({k for _, ks in bad_log[-MAX_BAD_STEPS:] for k in ks})
                    progress.close()
                    say(f"stopped: {MAX_BAD_STEPS} consecutive steps with a non-finite loss or gradient (steps "
                        f"{step - MAX_BAD_STEPS + 1}-{step}); clips: {', '.join(keys) or '(gradient only)'}; "
                        f"checkpoint ckpt-{step} written")
                    code = EXIT_FAILED
                    break
                if stop:
                    save(step)
                    progress.close()
                    say(f"interrupted at step {step} of {total}: checkpoint ckpt-{step} written; continue with "
                        "--resume")
                    code = EXIT_INTERRUPTED
                    break
                if step % cfg.train.ckpt_every == 0 or step == total:
                    save(step)
        except (GwdataError, OSError) as e:
            # e.g. a clip that cannot be decoded, a full disk: keep what the completed steps learned (one process:
            # with several, the other ranks cannot join the checkpoint's collectives)
            progress.close()
            where = ""
            if not info.distributed and step > start:
                save(step, snap)
                where = f"; checkpoint ckpt-{step} written (continue with --resume)"
            say(f"stopped at step {step} of {total} by an error: {e}{where}")
            code = EXIT_FAILED
    progress.close()
    log.close()
    skips.close()
    if spec.hooks.get("end") is not None:
        spec.hooks["end"](model, info.rank)
    if code == EXIT_OK:
        say(f"done: {total} steps; checkpoint {out / f'ckpt-{total}'}"
            + (f"; {corrupt} corrupt clip{'s' if corrupt != 1 else ''} skipped (listed in {out / SKIPPED})"
               if corrupt else ""))
    return code
