"""Recordings that survive their recorder (issue 14): a SIGKILLed `servocell run --record` leaves a file
the standard MCAP reader refuses; read_recording reads its complete chunks and says what was lost,
`servocell recording repair` makes it complete (and replay plays it); SIGTERM / SIGINT close the file
whole and stop the cell with the arm at rest, exit code 128 + the signal.

The file format part is checked on small files cut at every byte; the signals on the StopSignals
helper directly; two tests run the real command in a subprocess and signal it."""

from __future__ import annotations

import contextlib
import glob
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from _util import FakeSample, FakeSession  # noqa: E402
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from servocell.cell.cli import main
from servocell.cell.cli.signals import Interrupted, StopSignals
from servocell.cell.runtime.recording_file import (MAGIC, NotMcapError, RecordingError, has_footer,
                                                   inspect_recording, read_records, repair_recording,
                                                   repaired_name)

pytestmark = pytest.mark.timeout(90)

_PORT = [26000 + (os.getpid() * 37) % 3000]
SERVOCELL = [sys.executable, "-c", "import sys; from servocell.cell.cli import main; sys.exit(main(sys.argv[1:]))"]


def _port() -> int:
    _PORT[0] += 20
    return _PORT[0]


def _sleep_until(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


# --- small files written with the mcap writer, cut at every byte ---------------------------------


def _write_small(path: Path, n: int = 60, per_chunk: int = 7, compression=CompressionType.ZSTD) -> None:
    """n messages with log times 1..n on two channels, a chunk closed every per_chunk messages, a
    metadata record and an attachment: what a recorder flushing on a time bound writes."""
    with open(path, "wb") as f:
        w = Writer(f, compression=compression)
        w.start(profile="", library="test")
        w.add_metadata("servocell.nodes", {"cell": json.dumps("sim")})
        sid = w.register_schema("s", "jsonschema", b'{"type": "object"}')
        raw = w.register_channel("servocell/sim/a", "servocell.v1", 0)
        js = w.register_channel("servocell/sim/a/json", "json", sid, {"k": "v"})
        for i in range(1, n + 1):
            w.add_message(raw if i % 2 else js, i, f"message {i}".encode() * 3, i, sequence=i)
            if i % per_chunk == 0:
                w.flush()
            if i == n // 2:
                w.add_attachment(5, 6, "note.txt", "text/plain", b"hello")
        w.finish()


def _messages(records) -> list[tuple]:
    from mcap.records import Channel, Message

    topics, out = {}, []
    for r in records:
        if isinstance(r, Channel):
            topics[r.id] = r.topic
        elif isinstance(r, Message):
            out.append((topics[r.channel_id], r.log_time, r.data))
    return out


def _standard(path) -> list[tuple]:
    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages()]


def test_a_complete_file_reads_as_the_standard_reader_reads_it(tmp_path):
    p = tmp_path / "whole.mcap"
    _write_small(p)
    info, records = read_records(p)
    assert _messages(records) == _standard(p)
    assert info.complete and not info.truncated and has_footer(p)
    assert (info.messages, info.channels, info.schemas, info.metadata, info.attachments) == (60, 2, 1, 1, 1)
    assert (info.first_log_time, info.last_log_time) == (1, 60) and info.chunks == 9
    assert "complete MCAP" in info.describe()


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
def test_every_cut_recovers_exactly_the_complete_chunks_and_repairs(tmp_path, compression):
    whole = tmp_path / "whole.mcap"
    _write_small(whole, n=24, per_chunk=5, compression=compression)  # 5 chunks, 2.5-3 kB: every byte cut
    data = whole.read_bytes()
    with open(whole, "rb") as f:
        summary = make_reader(f).get_summary()
    chunk_ends = sorted((ci.chunk_start_offset + ci.chunk_length, ci.message_end_time) for ci in summary.chunk_indexes)
    data_end = summary.chunk_indexes[-1].chunk_start_offset  # well below the summary: where the cuts matter
    meta_end = summary.metadata_indexes[0].offset + summary.metadata_indexes[0].length
    ends = {end for end, _ in chunk_ends}
    cut_path = tmp_path / "cut.mcap"
    lost_chunks_said = 0
    for cut in range(len(MAGIC), len(data)):
        cut_path.write_bytes(data[:cut])
        info, records = read_records(cut_path)
        got = _messages(records)
        last = max([t for end, t in chunk_ends if end <= cut], default=0)
        assert [t for _, t, _ in got] == list(range(1, last + 1)), cut  # every message of a whole chunk, no other
        assert info.messages == last and not info.complete and info.truncated
        assert info.data_end <= cut and "TRUNCATED" in info.describe()
        lost_chunks_said += info.lost_chunk_log_times is not None
        if cut < data_end and (cut % 23 == 0 or cut in ends):  # the repaired file: what the standard reader opens
            out = repair_recording(cut_path, tmp_path / "fixed.mcap")
            assert out.messages == last
            assert _standard(tmp_path / "fixed.mcap") == got
            with open(tmp_path / "fixed.mcap", "rb") as f:
                r = make_reader(f)
                assert r.get_summary().statistics.message_count == last
                assert [m.name for m in r.iter_metadata()] == (["servocell.nodes"] if cut >= meta_end else [])
    assert lost_chunks_said > 100  # a cut inside a chunk says which log times it held


def test_a_cut_chunk_says_the_log_times_it_held(tmp_path):
    whole = tmp_path / "whole.mcap"
    _write_small(whole)
    with open(whole, "rb") as f:
        ci = make_reader(f).get_summary().chunk_indexes[3]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole.read_bytes()[:ci.chunk_start_offset + ci.chunk_length // 2])
    info = inspect_recording(cut)
    assert info.lost_chunk_log_times == (ci.message_start_time, ci.message_end_time) == (22, 28)
    assert info.messages == 21 and info.last_log_time == 21
    assert f"Chunk record at byte {ci.chunk_start_offset}" in info.describe()
    assert info.discarded_bytes == cut.stat().st_size - ci.chunk_start_offset


def test_a_corrupt_chunk_is_skipped_and_said_the_rest_is_read(tmp_path):
    whole = tmp_path / "whole.mcap"
    _write_small(whole, compression=CompressionType.NONE)
    with open(whole, "rb") as f:
        ci = make_reader(f).get_summary().chunk_indexes[2]
    data = bytearray(whole.read_bytes())
    mid = ci.chunk_start_offset + ci.chunk_length - 20  # inside the chunk's records: its CRC no longer holds
    data[mid:mid + 4] = b"XXXX"
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    info, records = read_records(bad)
    times = [t for _, t, _ in _messages(records)]
    assert times == [t for t in range(1, 61) if not 15 <= t <= 21]  # the third chunk (15..21) skipped
    assert len(info.skipped_chunks) == 1 and f"byte {ci.chunk_start_offset}" in info.skipped_chunks[0]
    assert "CRC" in info.skipped_chunks[0] or "crc" in info.skipped_chunks[0]
    assert main(["recording", "check", str(bad)]) == 1  # complete, but a chunk lost: worth a look


def test_a_zero_filled_tail_stops_the_walk_there(tmp_path):
    whole = tmp_path / "whole.mcap"
    _write_small(whole)
    with open(whole, "rb") as f:
        ci = make_reader(f).get_summary().chunk_indexes[4]
    data = whole.read_bytes()[:ci.chunk_start_offset] + bytes(4096)  # a power cut: pages of zeros
    p = tmp_path / "zeros.mcap"
    p.write_bytes(data)
    info = inspect_recording(p)
    assert info.messages == 28 and info.data_end == ci.chunk_start_offset
    assert "zero byte" in info.stop_reason


def test_files_that_are_not_mcap_are_refused_naming_the_file(tmp_path, capsys):
    for name, content, words in (("empty.mcap", b"", "it is empty"), ("text.mcap", b"hello world\n", "hello"),
                                 ("short.mcap", MAGIC[:4], "starts with")):
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(NotMcapError, match=words) as exc:
            inspect_recording(p)
        assert str(p) in str(exc.value)
        assert main(["recording", "check", str(p)]) == 2
        assert main(["recording", "repair", str(p)]) == 2
        assert not repaired_name(p).exists()  # nothing written
        err = capsys.readouterr().err
        assert "not an MCAP file" in err and str(p) in err
    with pytest.raises(RecordingError, match="cannot read it"):
        inspect_recording(tmp_path / "missing.mcap")


def test_repair_never_overwrites_its_input_unless_told(tmp_path, capsys):
    whole = tmp_path / "run.mcap"
    _write_small(whole)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole.read_bytes()[:whole.stat().st_size // 2])
    before = cut.read_bytes()
    assert main(["recording", "check", str(cut)]) == 1
    assert main(["recording", "repair", str(cut), "-o", str(cut)]) == 2
    assert "--in-place" in capsys.readouterr().err and cut.read_bytes() == before
    assert main(["recording", "repair", str(cut), "-o", str(tmp_path / "x.mcap"), "--in-place"]) == 2
    assert "in place" in capsys.readouterr().err and not (tmp_path / "x.mcap").exists()
    assert main(["recording", "repair", str(cut)]) == 0  # default: next to it, .repaired.mcap
    fixed = tmp_path / "cut.repaired.mcap"
    assert cut.read_bytes() == before and has_footer(fixed)
    n = len(_standard(fixed))
    assert n > 0 and f"repaired -> {fixed}: {n} messages" in capsys.readouterr().out
    assert main(["recording", "repair", str(cut), "--in-place"]) == 0
    assert has_footer(cut) and _standard(cut) == _standard(fixed)
    assert main(["recording", "check", str(cut)]) == 0
    assert not list(tmp_path.glob(".*.tmp*"))  # no temporary file left


# --- the recorder: a chunk on the disk within FLUSH_PERIOD_S -------------------------------------


_Sample, _Session = FakeSample, FakeSession


def test_the_recorder_puts_a_message_in_the_file_within_its_flush_period(tmp_path):
    from servocell.cell.runtime import messages as msg
    from servocell.cell.runtime.record import Recorder

    s, path = _Session(), tmp_path / "live.mcap"
    rec = Recorder(s, "sim", str(path), {"cell": "sim"})
    try:
        for i in range(5):  # a few small messages: far from a full chunk (CHUNK_BYTES)
            s.callback(_Sample("servocell/sim/arm/state",
                               msg.encode_arm_state(i, time.monotonic_ns(), np.eye(4), np.zeros(6))))
        t0 = time.monotonic()
        # the file as a kill would leave it: the messages are there within a second (FLUSH_PERIOD_S
        # 0.25 s; the rest is slack for the writer thread on a loaded machine)
        # each arm state: raw, JSON (/arm/state) and its transform (/tf)
        assert _sleep_until(lambda: inspect_recording(path).messages == 15, 1.0), inspect_recording(path).describe()
        assert time.monotonic() - t0 >= Recorder.FLUSH_PERIOD_S * 0.5  # not at once: on its time bound
        info = inspect_recording(path)
        assert info.truncated and info.chunks >= 1, info.describe()
    finally:
        rec.close()
    info = inspect_recording(path)
    assert info.complete and info.messages == 15 and has_footer(path)
    rec.close()  # idempotent


# --- SIGINT / SIGTERM as a stop request (cli/signals.py) ------------------------------------------


def _signal_self(signum: int) -> None:
    os.kill(os.getpid(), signum)


def test_a_signal_before_the_run_raises_after_it_asks_to_stop_then_raises():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Interrupted) as exc:
        with StopSignals():
            _signal_self(signal.SIGTERM)
            time.sleep(2.0)
    assert exc.value.exit_code == 143 and "before the run started" in str(exc.value)
    assert signal.getsignal(signal.SIGTERM) is before  # put back

    asked = []
    with StopSignals() as stop:
        stop.request_mode(lambda signum: asked.append((signum, threading.current_thread().name)))
        _signal_self(signal.SIGINT)
        assert _sleep_until(lambda: asked, 2.0)  # asked in the helper thread, nothing raised here
        assert asked == [(signal.SIGINT, "stop-signals")] and stop.requested and stop.exit_code == 130
        with pytest.raises(Interrupted, match="received again"):
            _signal_self(signal.SIGINT)  # the second one: at once
            time.sleep(2.0)

    with StopSignals() as stop:
        stop.request_mode(lambda signum: False)  # cannot stop the normal way: at once
        with pytest.raises(Interrupted, match="not running yet"):
            _signal_self(signal.SIGTERM)
            time.sleep(2.0)

    t0 = time.monotonic()
    with StopSignals() as stop:
        stop.request_mode(lambda signum: True, grace_s=0.3)
        with pytest.raises(Interrupted, match="did not stop within 0.3 s"):
            _signal_self(signal.SIGTERM)
            time.sleep(5.0)  # the work that does not stop
    assert time.monotonic() - t0 < 4.0

    with StopSignals() as stop:
        stop.request_mode(lambda signum: True, grace_s=0.3)
        stop.finishing()
        _signal_self(signal.SIGTERM)
        _signal_self(signal.SIGTERM)
        time.sleep(0.5)  # only noted
    assert stop.signum == signal.SIGTERM and stop.count == 2


# --- the real command, signalled --------------------------------------------------------------------


class _Run:
    """`servocell run --duration 20 --record F` in a subprocess; its stderr read in a thread."""

    def __init__(self, tmp_path: Path, *extra: str) -> None:
        self.record = tmp_path / "run.mcap"
        self.report = tmp_path / "run.json"
        self.proc = subprocess.Popen(  # a process group of its own, as a command started from a terminal
            [*SERVOCELL, "run", "--duration", "20", "--record", str(self.record), "--report", str(self.report),
             "--base-port", str(_port()), *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            start_new_session=True)
        self.err: list[str] = []
        self.out: list[str] = []
        self.running = threading.Event()
        self._readers = [threading.Thread(target=self._read, args=(self.proc.stderr, self.err), daemon=True),
                         threading.Thread(target=self._read, args=(self.proc.stdout, self.out), daemon=True)]
        for r in self._readers:
            r.start()

    def _read(self, stream, lines: list[str]) -> None:
        for line in stream:
            lines.append(line)
            if "cell running" in line:
                self.running.set()

    def wait_running(self, timeout: float = 40.0) -> None:
        if not self.running.wait(timeout):
            self.proc.kill()
            pytest.fail("the cell did not run: " + "".join(self.err[-30:]))

    def descendants(self) -> list[int]:
        out, todo = [], [self.proc.pid]
        while todo:
            for f in glob.glob(f"/proc/{todo.pop()}/task/*/children"):
                with open(f) as fh:
                    kids = [int(x) for x in fh.read().split()]
                out += kids
                todo += kids
        return out

    def finish(self, timeout: float = 30.0) -> tuple[int, str, str]:
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            pytest.fail("servocell run did not exit: " + "".join(self.err[-30:]))
        for r in self._readers:
            r.join(5.0)
        return self.proc.returncode, "".join(self.out), "".join(self.err)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has finished
    except (FileNotFoundError, ProcessLookupError):
        return False


def test_a_sigkilled_recording_is_recovered_repaired_and_replayed(tmp_path, caplog):
    from servocell.cell.runtime.record import read_recording, replay

    run = _Run(tmp_path)
    run.wait_running()
    # servoing: frames, features, twists flowing into the recording (read as it grows: a loaded
    # machine may halve the camera's rate)
    def frames_recorded() -> int:
        with contextlib.suppress(Exception):
            return sum(k.endswith("/frame") for k, _, _ in read_recording(str(run.record))[1])
        return 0

    time.sleep(2.0)
    end = time.monotonic() + 20.0
    while frames_recorded() <= 40 and time.monotonic() < end:
        time.sleep(0.5)
    caplog.clear()
    children = run.descendants()
    t_kill = time.time_ns()  # the recorder's log times are time.time_ns() at arrival
    run.proc.kill()
    code, _, _ = run.finish()
    assert code == -signal.SIGKILL
    # the killed runtime's nodes and emulator see it gone and exit (their orphan watches)
    assert _sleep_until(lambda: not [p for p in children if _alive(p)], 15.0), [p for p in children if _alive(p)]

    raw = run.record
    assert not has_footer(raw)
    with open(raw, "rb") as f, pytest.raises(McapError):  # what the standard reader does with it
        list(make_reader(f).iter_messages())

    with caplog.at_level(logging.WARNING, logger="servocell"):
        meta, msgs = read_recording(str(raw))
    warning = " ".join(r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING)
    info = inspect_recording(raw)
    assert "TRUNCATED" in warning and f"recovered {info.messages} messages" in warning, warning
    assert f"{info.span_s:.2f} s" in warning
    frames = [t for k, t, _ in msgs if k.endswith("/frame")]
    assert len(msgs) > 300 and len(frames) > 30, info.describe()
    assert {s["kind"] for s in meta["specs"]} == {"tracker", "servo", "arm"}
    lost_s = (t_kill - info.last_log_time) * 1e-9
    assert 0 <= lost_s < 1.0, info.describe()  # the kill lost under a second (measured: 0.1-0.3 s)

    fixed = tmp_path / "fixed.mcap"
    assert main(["recording", "repair", str(raw), "-o", str(fixed)]) == 0
    with open(fixed, "rb") as f:
        r = make_reader(f)
        assert r.get_summary().statistics.message_count == info.messages
        assert [m.name for m in r.iter_metadata()] == ["servocell.nodes", "servocell.foxglove"]
    _, records = read_records(raw)
    assert _standard(fixed) == sorted(_messages(records), key=lambda m: m[1])
    assert read_recording(str(fixed)) == (meta, msgs)

    out = replay(str(fixed), base_port=_port())
    assert out["recording"]["complete"] and out["recording"]["truncated"] is None
    assert out["frames"] == len(frames) and out["running_twists"]["replayed"] > 10, out
    assert out["running_twists"]["same_frame"] >= out["running_twists"]["recorded"] - 3, out
    assert max(out["mean_abs_difference"]) < 1e-6, out


@pytest.mark.parametrize("name, group", [("SIGTERM", False), ("SIGINT", True)],
                         ids=["SIGTERM to the runtime", "SIGINT to the process group (Ctrl-C)"])
def test_a_signal_stops_the_cell_as_its_duration_would_and_closes_the_recording(tmp_path, name, group):
    from servocell.cell.runtime import messages as msg
    from servocell.cell.runtime.record import read_recording

    signum = getattr(signal, name)
    run = _Run(tmp_path)
    run.wait_running()
    time.sleep(1.5)
    children = run.descendants()
    if group:  # a terminal's Ctrl-C: every process of the group, the nodes and the UR emulator too
        os.killpg(run.proc.pid, signum)
    else:
        run.proc.send_signal(signum)
    code, out, err = run.finish()
    assert code == 128 + signum == {"SIGTERM": 143, "SIGINT": 130}[name], err[-3000:]
    assert f"{name} received: stopping as at the end of --duration" in err
    assert f"stopped by {name}, the recording {run.record} is complete: exit code {128 + signum}" in err
    assert "Traceback" not in err, err[-3000:]
    assert "converged after" in out  # the run's outcome line, as at the end of --duration
    rep = json.loads(run.report.read_text())
    assert any(f"{name} received" in e for e in rep["events"]), rep["events"]
    assert "translation_error_m" in rep["final"]  # the emulator answered to the end (Ctrl-C: it ignores it)
    # every node and the emulator closed by the run itself (a loaded machine may take a moment to reap)
    assert _sleep_until(lambda: not [p for p in children if _alive(p)], 5.0), [p for p in children if _alive(p)]

    with open(run.record, "rb") as f:  # complete: the standard reader and its summary
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None and summary.statistics.message_count > 300
        assert [m.name for m in r.iter_metadata()] == ["servocell.nodes", "servocell.foxglove"]
    _, msgs = read_recording(str(run.record))
    speeds = [float(np.linalg.norm(msg.decode(d).body.tcp_twist)) for k, _, d in msgs if k.endswith("/arm/state")]
    assert max(speeds) > 1e-3  # it moved ...
    assert max(speeds[-10:]) < 1e-9  # ... and is at rest at the end of the recording
    stops = [msg.decode(d).body.reason for k, _, d in msgs if "/operator/" in k]
    assert f"{name} received" in stops


def test_servocell_record_ends_on_sigterm_with_a_complete_file(tmp_path):
    from servocell.cell.runtime import messages as msg
    from servocell.cell.runtime.bus import BusConfig, data_publisher, open_session

    bus = BusConfig(cell="sim", base_port=_port()).with_free_ports(1).for_node(0, 1)
    out = tmp_path / "rec.mcap"
    with open_session(bus) as s:
        pub = data_publisher(s, "servocell/sim/arm/state")
        p = subprocess.Popen([*SERVOCELL, "record", "--cell", "sim", "--connect", bus.endpoint(0), "--out", str(out),
                              "--duration", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            def published_and_on_disk() -> bool:  # the recorder's chunks reach the file while it records
                pub.put(msg.encode_arm_state(0, time.monotonic_ns(), np.eye(4), np.zeros(6)))
                return out.exists() and out.stat().st_size > 0 and inspect_recording(out).messages > 20
            assert _sleep_until(published_and_on_disk, 20.0), p.stderr.read() if p.poll() is not None else "no data"
            p.send_signal(signal.SIGTERM)
            stdout, stderr = p.communicate(timeout=20)
        finally:
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert p.returncode == 143, stderr
    assert "stopped by SIGTERM, the recording is complete: exit code 143" in stderr
    with open(out, "rb") as f:
        n = make_reader(f).get_summary().statistics.message_count
    # each arm state: raw, and on the Foxglove channels its JSON document and its transform
    assert n > 20 and f"recorded {n // 3} messages to {out} (0 dropped, {2 * n // 3} on the Foxglove" in stdout, stdout
