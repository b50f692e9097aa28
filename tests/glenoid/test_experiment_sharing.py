"""Experiment units: configurations sharing a detector share its work without changing results; the
main process does not keep a world (and pybullet's one EGL renderer) open after a unit."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from surgapp.session.sweep import unit_seed
from surgapp_glenoid import experiment
from surgapp_glenoid.datasets import DATASETS
from surgapp_glenoid.experiment import ErrorSources, keep_worlds, sample_batch
from surgapp_glenoid.workspace import T_A_cam

_spec_mod = importlib.util.spec_from_file_location("_glenoid_ds_tests", Path(__file__).with_name("test_experiment_datasets.py"))
_ds = importlib.util.module_from_spec(_spec_mod)
_spec_mod.loader.exec_module(_ds)


def test_shared_detection_gives_each_configuration_its_own_results():
    views = [T_A_cam(6, -4, 0.45), T_A_cam(-8, 10, 0.55)]
    both = sample_batch(_ds._spec(DATASETS["B"], ErrorSources(), views, frames=2,
                                  configs=("SIFT-EPnP", "SIFT-SQPnP")), unit_seed(3, "share"))
    for name in ("SIFT-EPnP", "SIFT-SQPnP"):
        alone = sample_batch(_ds._spec(DATASETS["B"], ErrorSources(), views, frames=2, configs=(name,)),
                             unit_seed(3, "share"))
        assert [r for r in both.records if r.configuration == name] == list(alone.records)
        shared_poses = [d.T_cam_target_est for d in both.details if d.configuration == name]
        assert shared_poses == [d.T_cam_target_est for d in alone.details]
        assert any(r.ok for r in alone.records)


def test_main_process_closes_its_world_after_a_unit_unless_kept():
    spec = _ds._spec(_ds._clean(), ErrorSources(), [T_A_cam(0, 0, 0.45)])
    sample_batch(spec, unit_seed(1, "w"))
    assert experiment._WORLDS == {}
    with keep_worlds():
        sample_batch(spec, unit_seed(1, "w"))
        world = next(iter(experiment._WORLDS.values()))
        sample_batch(spec, unit_seed(1, "w2"))
        assert next(iter(experiment._WORLDS.values())) is world   # built once inside the block
    assert experiment._WORLDS == {} and world.world._closed
    # a world opened now gets the EGL renderer again when the process has it
    from surgapp.sim.world import SimWorld
    with SimWorld.from_config({"renderer": "auto"}) as w:
        assert w.renderer == world.world.renderer
