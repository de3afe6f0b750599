"""Emit the synthetic world in any source's native on-disk layout: `gwdata synth SOURCE --out DIR`.

One entry point over the four fixture writers, with small defaults that write in about a minute on two cores,
so anyone can try `gwdata convert` without a dataset download (and the demo builds on it).
"""

from __future__ import annotations

from pathlib import Path

from .world import World

SOURCES = ("nuscenes", "openscene", "paralleldomain", "realdrivesim")
SCENE_SECONDS = 8.0  # each scene/log covers this much of the drive: 16 frames at 2 Hz, one trajectory horizon
_OPENSCENE_LOG = "2021.05.12.22.00.38_veh-35_01008_01518"


#: image scale of each source's native camera when none is given (`gwdata synth --help` names these)
DEFAULT_SCALES = {"nuscenes": 0.5, "openscene": 0.5, "paralleldomain": 0.5, "realdrivesim": 0.25}


def write_native(source: str, root, scenes: int = 2, seed: int = 0, scale=None) -> dict:
    """Write ``scenes`` scenes of World(seed) as ``source``'s native dataset under ``root``.

    Args:
        source: one of :data:`SOURCES`.
        root: the dataset root to create (what `gwdata convert SOURCE --root` takes).
        scenes: number of scenes (logs for OpenScene), consecutive stretches of the drive.
        seed: World seed.
        scale: image scale of the dataset's native camera (default: :data:`DEFAULT_SCALES`).
    Returns:
        {"source", "root", "scenes", "world_seed", "details"} where details is the writer's own return value.
    """
    if source not in SOURCES:
        raise ValueError(f"unknown source {source!r}; known: {', '.join(SOURCES)}")
    if scenes < 1:
        raise ValueError("scenes must be >= 1")
    world = World(seed=seed, duration_s=max(40.0, 2.0 + scenes * SCENE_SECONDS + 5.0))
    root = Path(root)
    scale = DEFAULT_SCALES[source] if scale is None else scale
    starts = [2.0 + k * SCENE_SECONDS for k in range(scenes)]
    n2hz = int(SCENE_SECONDS / 0.5)
    if source == "nuscenes":
        from .nuscenes_writer import SceneSpec, write_nuscenes
        details = write_nuscenes(root, world, scenes=[SceneSpec(f"scene-{k + 1:04d}", t, n2hz)
                                                      for k, t in enumerate(starts)],
                                 scale=scale, images={"CAM_FRONT"}, radar=False,
                                 lidar_sweeps=0, camera_sweeps=0)
    elif source == "openscene":
        from .openscene_writer import LogSpec, write_openscene
        details = write_openscene(root, world, logs=[LogSpec(f"{_OPENSCENE_LOG[:-5]}{k:05d}", t0=t, n_frames=n2hz)
                                                     for k, t in enumerate(starts)],
                                  scale=scale, render_cameras=("CAM_F0",))
    elif source == "paralleldomain":
        from .dgp_writer import write_paralleldomain
        details = write_paralleldomain(root, world, scenes=[{"t0": t} for t in starts],
                                       scale=scale, n_frames=int(SCENE_SECONDS * 10))
    else:
        from .dgp_writer import write_realdrivesim
        details = write_realdrivesim(root, world, scenes=[{"t0": t} for t in starts],
                                     scale=scale, n_frames=n2hz)
    return {"source": source, "root": str(root), "scenes": scenes, "world_seed": seed, "details": details}
