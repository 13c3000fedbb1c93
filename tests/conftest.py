import math
from pathlib import Path

import pytest

from bridges.mavlink_hil import Mode
from hil.bench import Bench, BenchConfig


def ground_scenario(bench: Bench, seconds: float) -> None:
    """The ground-recovery scenario, shortened: hold at -20 deg, ground mode, arm, release, run."""
    bench.hold_at_pitch(math.radians(-20.0))
    bench.run_for(1.2)  # still: the FC calibrates its gyros
    bench.vehicle.set_mode(Mode.GROUND)
    bench.vehicle.arm()
    bench.release()
    bench.run_for(seconds)


@pytest.fixture
def make_bench(tmp_path: Path):
    """Factory of started loopback benches in tmp folders; all closed at teardown."""
    benches: list[Bench] = []

    def _make(name: str = "run", **kw) -> Bench:
        b = Bench(BenchConfig(out_dir=tmp_path / name, **kw))
        benches.append(b)
        return b.start()

    yield _make
    for b in benches:
        b.close()
