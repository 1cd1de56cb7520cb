"""benchmarks/bench_train.py: interleaving trainers must not change what each computes."""

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_train.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_train", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore")
def test_interleaved_trainers_compute_what_they_would_alone():
    """ppo_crop's bounded and sampled boxes over 2 updates are the same alone and interleaved with ppo (and the
    peer, when installed), because each runner keeps its own RNG states."""
    bench = _bench()
    env = "crop_verify/FixedObstacles-v0"

    def run(names):
        runners = {n: bench.Peer(env, 0) if n == "sb3_ppo" else bench.Ours(env, n, 500, 0, None) for n in names}
        try:
            return bench.interleaved(runners, 2 * runners[names[0]].batch)
        finally:
            for runner in runners.values():
                runner.close()

    alone = run(["ppo_crop"])["ppo_crop"]
    others = ["ppo"] + (["sb3_ppo"] if bench._has_sb3() else [])
    together = run([*others, "ppo_crop"])
    assert together["ppo_crop"][1] == alone[1] and alone[1][0] > 0
    assert all(rate[0] > 0 and rate[1] > 0 for rate, _ in together.values())
