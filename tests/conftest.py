import signal
from pathlib import Path

import pytest

from hil import stand_up_and_arm
from hil.bench.bench import Bench, BenchConfig

# Tests Ctrl-C the processes they start (hil serve, the hub). A shell's background job (`cmd &`,
# nohup) starts with SIGINT ignored, and children inherit that, so the Ctrl-C would do nothing:
# take SIGINT back here, as an interactive shell would have it.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# For real-time tests of something other than stall detection: a loaded CI machine can pause a
# process longer than the bench's 100 ms stall limit, and that is not what they test.
LENIENT_STALL_S = 1.0


def ground_scenario(bench: Bench, seconds: float) -> None:
    """The ground-recovery scenario, shortened: hold at -20 deg, ground mode, arm, release, run."""
    stand_up_and_arm(bench, pitch_deg=-20.0)  # the plans' helper: the same steps as ground_recovery's start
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
