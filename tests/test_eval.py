"""eval.py: the metrics on exact cases and a short run of the random policy on a coarse towel."""
import numpy as np
import pytest

import eval as evaluation
from taichi_cloth.garments import make_garment
from taichi_cloth.tasks import generate_tasks


def test_summary_metrics_exact():
    result = {"initial": np.array([0.2, 0.4]), "final": np.array([0.5, 0.7]), "best": np.array([0.6, 0.7]),
              "improved": 3, "actions": 4}
    row = evaluation.summarise(result)
    assert row["final_coverage"] == pytest.approx(0.6) and row["delta_coverage"] == pytest.approx(0.3)
    assert row["percent_positive"] == pytest.approx(75.0) and row["best_coverage"] == pytest.approx(0.65)
    assert row["final_coverage_ci95"] == pytest.approx(1.96 * np.std([0.5, 0.7], ddof=1) / np.sqrt(2))


def test_random_policy_episodes(tmp_path):
    path = tmp_path / "towel.npz"
    generate_tasks(make_garment("towel", seed=0, spacing=0.05), n=3, seed=0, batch=2).save(path)
    policy = evaluation.RandomPolicy(seed=0)
    result = evaluation.evaluate(policy, str(path), episodes=3, num_envs=2, max_steps=2)
    assert len(result["final"]) == 3 and 0 < result["actions"] <= 6
    np.testing.assert_allclose(np.sort(result["initial"]), np.sort(generate_initial(path)), rtol=1e-6)
    assert (result["best"] >= np.maximum(result["final"], 0) - 1e-12).all()
    again = evaluation.evaluate(evaluation.RandomPolicy(seed=0), str(path), episodes=3, num_envs=2, max_steps=2)
    np.testing.assert_array_equal(again["final"], result["final"])  # seeded: the same episodes


def generate_initial(path):
    from taichi_cloth.tasks import load_tasks
    return load_tasks(path).initial_coverage


def test_bad_arguments():
    with pytest.raises(SystemExit, match="unknown categories"):
        evaluation.main(["--policy", "random", "--categories", "hat"])
    with pytest.raises(SystemExit, match="unknown policy"):
        evaluation.load_policy("no-such-checkpoint.pt")


@pytest.mark.parametrize("name", ["pretrained", "ppo-scratch", "clothppo"])
def test_shipped_checkpoints_load_safely_with_the_cpu_preset(name):
    import train
    policy = evaluation.load_policy(name)
    assert policy.resolution == train.PRESETS["cpu"]["resolution"]
    assert policy.maps.shape[:2] == (train.PRESETS["cpu"]["rotations"], 3)
    ckpt = train.load_checkpoint(evaluation.CHECKPOINTS / f"{name}.pt")
    assert ckpt["preset"] == "cpu" and (ckpt["critic"] is None) == (name == "pretrained")
    assert (evaluation.CHECKPOINTS / f"{name}.pt").stat().st_size < 10e6
