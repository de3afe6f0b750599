"""A short CPU run of stage 3 on two synthetic clips must cut the plain, unweighted errors - masked depth L1,
future-depth L1, trajectory L1 (metres) - by at least 30 %. The total loss alone is not evidence: it can fall
through the confidence term while the predictions do not improve."""

import torch

import gwmodel
from gwmodel.losses import compute_losses
from tests.modelbatch import make_batch

STEPS = 40


def test_overfit_two_clips_cuts_plain_errors():
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        cfg = gwmodel.preset("tiny")
        model = gwmodel.build_model(cfg)
        batch = make_batch(2, hw=(56, 112), n_obs=2, n_fut=4, sparse=0.3)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
        warm = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / 5))
        with torch.no_grad():
            before = compute_losses(model.eval()(batch, "3"), batch, cfg, "3").errors
        model.train()
        for _ in range(STEPS):
            res = compute_losses(model(batch, "3"), batch, cfg, "3")
            opt.zero_grad()
            res.total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
            opt.step()
            warm.step()
        with torch.no_grad():
            after = compute_losses(model.eval()(batch, "3"), batch, cfg, "3").errors
    finally:
        torch.set_num_threads(n_threads)
    for key in ("depth_l1", "future_depth_l1", "traj_l1"):
        assert after[key] <= 0.7 * before[key], (key, before[key], after[key])
