"""36 simulated spot captures of a room corner from a camera panning on a misaligned stage.

Real raw frames of the foundation simulator through the spot pipeline (not ray casts), built once
per session with the experiment's own settings (``experiments/fusion_rotation.toml``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def experiment():
    from tofeval.studies.fusion_rotation import load_fusion_experiment

    return load_fusion_experiment(ROOT / "experiments" / "fusion_rotation.toml")


@pytest.fixture(scope="session")
def pan(experiment):
    from tofeval.studies import fusion_rotation as fr

    model, study, seed = experiment.model, experiment.fusion, experiment.experiment.seed
    setup = fr.case_setup(study, model, "pan", seed)
    t_int = fr.locked_exposure(model, study, "pan", seed)
    clouds = [fr.simulate_capture(model, study, "pan", i, seed=seed, integration_time_s=t_int,
                                  noise_seed=np.random.default_rng([seed, i]))
              for i in range(study.pan.n_captures)]
    return setup, clouds
