"""The emulated FC is a separate OS process behind a real pty; losing it fails clearly."""
import contextlib
import errno
import os
import re
import resource
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from pymavlink.dialects.v20 import common as mavlink

from hil.bench.bench import FcLinkError
from hil.bench.config import BenchConfig

from conftest import LENIENT_STALL_S, ground_scenario


def _mavlink_types(mcap_path, topic):
    mav = mavlink.MAVLink(None, 1, 1)
    mav.robust_parsing = True
    types = []
    with open(mcap_path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=[topic]):
            types += [m.get_type() for m in mav.parse_buffer(message.data) or []]
    return types


def test_fc_runs_in_its_own_process_on_a_pty(make_bench):
    b = make_bench()
    proc = b.target.proc
    assert proc.pid != os.getpid() and proc.poll() is None
    assert b.fc.endpoint.link.url.startswith("pty:/dev/pts/")
    ground_scenario(b, 0.5)
    assert b.vehicle.heartbeats >= 1 and b.vehicle.armed


def test_killing_the_fc_fails_with_the_link_named_and_keeps_the_recording(make_bench):
    b = make_bench()
    ground_scenario(b, 1.0)
    link_url = b.fc.endpoint.link.url
    os.kill(b.target.proc.pid, signal.SIGKILL)
    b.target.proc.wait()
    with pytest.raises(FcLinkError) as err:
        b.run_for(1.0)
    text = str(err.value)
    assert link_url in text and "HIL_ACTUATOR_CONTROLS" in text
    assert "last frame received: HIL_ACTUATOR_CONTROLS" in text or "last frame received: HEARTBEAT" in text
    t_fail = b.physics.time_s
    b.close()
    types_tx = _mavlink_types(b.mcap_path, "/hil/mavlink/tx")
    types_rx = _mavlink_types(b.mcap_path, "/hil/mavlink/rx")
    assert types_tx.count("HIL_SENSOR") >= int(t_fail * 400) - 1
    assert types_rx.count("HIL_ACTUATOR_CONTROLS") >= int(t_fail * 400) - 2
    with open(b.mcap_path, "rb") as f:
        events = [m.data for _, ch, m in make_reader(f).iter_messages(topics=["/hil/events"])]
    assert any(b'"fc_lost"' in e for e in events)


def test_a_stalled_fc_times_out_instead_of_hanging(make_bench):
    b = make_bench(fc_timeout_s=0.3)
    ground_scenario(b, 0.2)
    os.kill(b.target.proc.pid, signal.SIGSTOP)
    try:
        with pytest.raises(FcLinkError, match="no reply within 0.3 s"):
            b.run_for(0.1)
    finally:
        os.kill(b.target.proc.pid, signal.SIGCONT)


def _rerun_env(tmp_path):
    """No analytics from the rerun CLI in tests: a config folder of the test's own."""
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "xdg"))
    subprocess.run([str(Path(sys.executable).with_name("rerun")), "analytics", "disable"], env=env,
                   capture_output=True, timeout=60)
    return env


def test_a_bench_killed_mid_run_leaves_a_readable_prefix(tmp_path):
    """kill -9 of the bench process itself: complete chunks survive (brief: MCAP section)."""
    import subprocess
    import sys
    import textwrap
    from mcap.stream_reader import StreamReader
    from mcap.records import Message
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(os.path.dirname(__file__))!r})
        from pathlib import Path
        from hil.bench.bench import Bench, BenchConfig
        from conftest import ground_scenario
        b = Bench(BenchConfig(out_dir=Path({str(tmp_path)!r}))).start()
        ground_scenario(b, 3.0)
        os.kill(b.target.proc.pid, signal.SIGKILL)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    subprocess.run([sys.executable, "-c", script], timeout=120)
    n = 0
    with open(tmp_path / "run.mcap", "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                n += isinstance(record, Message)
        except (McapError, EOFError):
            pass  # the unfinished tail
    assert n > 1000  # ~3 s at 400 Hz, minus at most the open chunk
    # at most one second of sim data is lost (the recorder closes a chunk every sim second),
    # and hil view still opens the file
    from hil.record.runfile import read_run
    from hil.inspect.view import convert
    run = read_run(tmp_path / "run.mcap")
    assert run.truncated is not None
    t_last = run.series("ground_truth", "time_s")[-1]
    assert t_last >= 4.2 - 0.0025 - 1.0, f"only {t_last:.2f} s of the 4.2 s run survived"
    result = convert(tmp_path / "run.mcap", tmp_path / "killed.rrd")
    assert result["rows"]["/world/robot"] == len(run.series("ground_truth", "time_s"))
    verify = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(tmp_path / "killed.rrd")],
                            capture_output=True, text=True, timeout=120, env=_rerun_env(tmp_path))
    assert verify.returncode == 0, verify.stderr
    # and nothing of the bench is left running: the FC sees its pty close (the CAN hub died with the bench)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        left = subprocess.run(["pgrep", "-f", str(tmp_path)], capture_output=True, text=True).stdout.split()
        if not left:
            break
        time.sleep(0.1)
    assert not left, f"processes left behind: {left}"


def _machine_pause(b, pause_s: float) -> None:
    """Bench and FC both stop for pause_s, as when the VM is descheduled."""
    os.kill(b.target.proc.pid, signal.SIGSTOP)
    time.sleep(pause_s)  # the bench steps nothing meanwhile
    os.kill(b.target.proc.pid, signal.SIGCONT)


@pytest.mark.parametrize("pause_s", [0.0, 0.2])
def test_a_stalled_fc_in_real_time_is_detected_within_100_ms_of_sim_time(make_bench, pause_s):
    """SIGSTOP the emulated FC mid-run on the wall clock: the bench fails within its stall
    limit, naming the link and the last frame, and the recording closes. A machine pause just
    before (pause_s) changes nothing: the bench does not catch up with a burst of periods."""
    # lenient while standing up: an FC starved for 0.1 s by a loaded machine is no stall to find here
    b = make_bench(f"stall{pause_s}", fc="loopback:realtime", stall_timeout_s=LENIENT_STALL_S)
    ground_scenario(b, 0.5)
    if pause_s:
        _machine_pause(b, pause_s)
    b.config.stall_timeout_s = BenchConfig.stall_timeout_s  # the bench's own limit, from the stop on
    t_stop = b.physics.time_s
    os.kill(b.target.proc.pid, signal.SIGSTOP)
    try:
        with pytest.raises(FcLinkError, match=r"stalled: no reply .*last frame received: HIL_ACTUATOR_CONTROLS") as e:
            b.run_for(2.0)
    finally:
        os.kill(b.target.proc.pid, signal.SIGCONT)
    detected_s = b.physics.time_s - t_stop
    print(f"\nstall detected {detected_s * 1e3:.1f} ms of sim time after the FC stopped")
    assert detected_s <= 0.1 + 0.01, str(e.value)
    assert b.fc.endpoint.link.url in str(e.value)


def test_a_machine_pause_longer_than_the_stall_limit_is_not_a_stall(make_bench):
    """The bench and the FC paused together for 1.5 s, longer than the stall limit (1 s here,
    so that an FC starved by a loaded machine is not taken for a stalled one; its own HIL-lost
    failsafe is set past the pause): the FC answered everything the bench wrote, so the run
    goes on, and the deadlines the pause passed by are counted as missed."""
    b = make_bench("pause", fc="loopback:realtime,FS_HIL_TIMEOUT=5", stall_timeout_s=LENIENT_STALL_S)
    ground_scenario(b, 0.5)
    missed = b.pacing.missed_deadlines
    _machine_pause(b, 1.5 * LENIENT_STALL_S)
    b.run_for(0.5)
    assert b.vehicle.armed
    assert b.pacing.missed_deadlines - missed >= round(1.5 * LENIENT_STALL_S / b.physics.control_period_s) - 2


@contextlib.contextmanager
def _file_size_limit(limit_bytes: int):
    """The kernel's own per-file size limit (RLIMIT_FSIZE) on this process and what it starts:
    a write past it fails with EFBIG, as a full disk fails with ENOSPC, on a real file,
    without the privileges a small filesystem would need. SIGXFSZ is ignored, so the write
    returns the error instead of killing the process."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old_handler)


def test_a_full_disk_stops_the_run_with_a_clear_error_and_keeps_what_was_flushed(tmp_path):
    from hil.bench.bench import Bench, BenchConfig
    from hil.record.recorder import RecordingError
    from hil.record.runfile import read_run
    out = tmp_path / "full"
    b = Bench(BenchConfig(out_dir=out))
    with _file_size_limit(600_000):
        b.start()
        try:
            with pytest.raises(RecordingError, match=r"run.mcap: writing failed \(File too large\)") as e:
                ground_scenario(b, 10.0)
            t_fail = b.physics.time_s
        finally:
            b.close()
    assert e.value.errno == errno.EFBIG
    # the message names the sim time of the last chunk in the file, and the file holds it
    t_kept = float(re.search(r"readable up to its last complete chunk, sim time ([0-9.]+) s", str(e.value))[1])
    run = read_run(out / "run.mcap")
    t_last = run.series("ground_truth", "time_s")[-1]
    assert t_last >= t_kept - 0.0026, f"the file ends at {t_last:.3f} s, the error said {t_kept:.3f} s"
    # a chunk is closed every sim second; the writer thread reports a failure a little later
    # than it happened (it writes while the bench runs on), hence the allowance past 1 s
    assert t_kept >= t_fail - 1.0 - 0.5, f"kept {t_kept:.2f} s of {t_fail:.2f} s"


def test_a_start_that_fails_leaves_no_process_and_a_finished_recording(tmp_path):
    """The FC refuses its parameters and exits: start() raises naming it, and what start()
    had opened is closed: no FC process is left, the CAN hub no longer listens, and run.mcap is readable."""
    from hil.bench.bench import Bench, BenchConfig
    out = tmp_path / "bad_start"
    b = Bench(BenchConfig(out_dir=out, fc="loopback:NO_SUCH_PARAM=1"))
    with pytest.raises(FcLinkError, match="before its first HEARTBEAT"):
        b.start()
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout.split()
    assert not left, f"processes left behind: {left}"
    with pytest.raises(ConnectionRefusedError):  # the bench's CAN hub closed its port
        socket.create_connection(("127.0.0.1", b.target.hub.port), timeout=2.0).close()
    with open(out / "run.mcap", "rb") as f:
        assert make_reader(f).get_summary() is not None  # closed properly: it has its summary
