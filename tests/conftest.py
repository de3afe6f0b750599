"""Shared fixtures: one synthetic world per test session (construction and its road table cost ~1 s), and one
small converted four-source mix (``tiny_mix``) for the model, training, evaluation and validation tests."""

from dataclasses import dataclass
from pathlib import Path

import pytest

from gwdata.synth import World


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op torch thread for a test module: on 2 shared cores a second thread only adds contention for
    the tiny model's tensors (use with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def world():
    """The default ground-truth world (seed 0, 40 s drive) shared by the converter tests."""
    return World(seed=0, duration_s=40.0)


# ----------------------------------------------------------------------------------------------------------------
# tiny_mix: the four native formats -> converted at 112x56 -> one 10:10:1:1 mix


TINY_SIZE = (112, 56)  # (W, H): multiples of the 14-px patch; plumbing-sized (a tiny-config step is ~0.1 s)
TINY_RATIO = "openscene=10,nuscenes=10,paralleldomain=1,realdrivesim=1"


@dataclass(frozen=True)
class TinyMix:
    """What the ``tiny_mix`` fixture returns (read-only: copy a dataset before changing it).

    Attributes:
        mix: Path of the mix manifest (``gwdata.mix`` format, ratio 10:10:1:1, seed 0, one epoch = all clips).
        datasets: {source name: Path of its converted dataset folder} for openscene, nuscenes, paralleldomain and
            realdrivesim (open with :func:`gwdata.open_dataset`).
        raw: {source name: Path of the native-format root it was converted from}.
        size: (W, H) of every clip's images (112, 56); clips hold 4 observed + 4 future frames at 0.5 s.
        world: the :class:`gwdata.synth.World` (seed 0) every source was rendered from (exact ground truth).
    Contents: openscene 13 clips (9 with a full 8-waypoint trajectory, camera CAM_F0), nuscenes 5 (1 with a
    trajectory, CAM_FRONT), paralleldomain 5 and realdrivesim 3 (dense depth, no trajectory, no agents). Every
    clip has depth on all 8 frames.
    """

    mix: Path
    datasets: dict
    raw: dict
    size: tuple
    world: object


def build_tiny_mix(base, world) -> TinyMix:
    """Write the four native fixtures of ``world`` under ``base``, convert them at TINY_SIZE and mix them 10:10:1:1
    (what the ``tiny_mix`` fixture returns; bench/bench_train.py builds the same data with it)."""
    from gwdata.assembly import ClipOptions
    from gwdata.convert import convert
    from gwdata.mix import write_mix
    from gwdata.synth.dgp_writer import write_paralleldomain, write_realdrivesim
    from gwdata.synth.nuscenes_writer import SceneSpec, write_nuscenes
    from gwdata.synth.openscene_writer import LogSpec, write_openscene

    base = Path(base)
    raw = {s: base / "raw" / s for s in ("openscene", "nuscenes", "paralleldomain", "realdrivesim")}
    # 20 OpenScene frames at 2 Hz: 13 clips, of which the 9 whose current frame has 4 s of log after it carry a
    # trajectory (the planning stages train on those)
    write_openscene(raw["openscene"], world, logs=[LogSpec("2021.05.12.22.00.38_veh-35_01008_01518", t0=2.0,
                                                           n_frames=20)], scale=0.08, render_cameras=("CAM_F0",))
    write_nuscenes(raw["nuscenes"], world, scenes=[SceneSpec("scene-0001", 2.0, 12)], scale=0.1, radar=False,
                   lidar_sweeps=0, camera_sweeps=0)
    write_paralleldomain(raw["paralleldomain"], world, scenes=1, scale=0.2, n_frames=40)
    write_realdrivesim(raw["realdrivesim"], world, scenes=1, scale=0.0625, n_frames=10)
    datasets = {}
    for source, root in raw.items():
        out = base / "converted" / source
        opts = {"split": None, "cameras": None}
        if source == "openscene":  # with its nuPlan map: DAC in score targets and evaluation comes from it
            opts["maps"] = str(root / "maps")
        summary = convert(source, root, out, ClipOptions(size=TINY_SIZE), opts,
                          workers=1, progress=False, echo=lambda *a, **k: None)
        assert summary.manifest is not None and not summary.errors, (source, summary.lines())
        datasets[source] = out
    mix_path = base / "stage1.mix.json"
    write_mix([datasets[s] for s in ("openscene", "nuscenes", "paralleldomain", "realdrivesim")], TINY_RATIO,
              mix_path, seed=0)
    return TinyMix(mix=mix_path, datasets=datasets, raw=raw, size=TINY_SIZE, world=world)


@pytest.fixture(scope="session")
def tiny_mix(tmp_path_factory, world):
    """Session-wide converted synthetic mix (see :class:`TinyMix`); about 25 s on 2 cores, built once."""
    return build_tiny_mix(tmp_path_factory.mktemp("tiny_mix"), world)
