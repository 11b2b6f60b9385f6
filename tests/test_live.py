"""Live sources: real MJPEG-over-HTTP streams served on 127.0.0.1 by the tests, a pipe into
stdin, realtime dropping and latency, reconnects, Ctrl-C, and the one-line opening errors."""

from __future__ import annotations

import csv
import http.server
import io
import itertools
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from monodist.camera import CalibrationSource
from monodist.cli import app
from monodist.detections import Detections
from monodist.distance import get_method
from monodist.errors import MonodistError
from monodist.io.live import (
    FrameBuffer,
    LiveOptions,
    LiveSource,
    StreamClock,
    display_name,
    is_live,
    live_stem,
)
from monodist.io.sinks import CsvSink, Sink
from monodist.io.sources import ImageSequenceSource, open_source
from monodist.pipeline import run

# The fake model with known boxes (two per frame) lives with the pipeline tests.
from test_pipeline import FAKE_NAMES, KITTI_PNG, write_fake_model

QUICK = LiveOptions(reconnects=2, backoff_s=0.05, max_backoff_s=0.1, timeout_s=2.0)


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    """The KITTI fixture frame at a quarter of its size (310x94), as a JPEG."""
    image = cv2.resize(cv2.imread(str(KITTI_PNG)), (310, 94), interpolation=cv2.INTER_AREA)
    return cv2.imencode(".jpg", image)[1].tobytes()


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_fake_model(tmp_path_factory.mktemp("model") / "fake.onnx")


class MjpegServer:
    """An MJPEG-over-HTTP stream (multipart/x-mixed-replace) on 127.0.0.1, one thread per
    client: `interval` s between frames, `limit` frames per connection (then it closes), and
    with `shutdown_after` it stops listening once a connection has sent its `limit`, so every
    reconnect is refused. `sent_at[i]`: when frame i of the latest connection was written."""

    def __init__(
        self, jpeg: bytes, interval: float = 0.02, limit: int | None = None, shutdown_after=False
    ) -> None:
        self.jpeg, self.interval, self.limit = jpeg, interval, limit
        self.shutdown_after = shutdown_after
        self.connections = 0
        self.sent_at: list[float] = []
        self.closing = threading.Event()
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args: object) -> None:
                pass

            def do_GET(self) -> None:
                server.serve(self)

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/stream"
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()

    def serve(self, handler: http.server.BaseHTTPRequestHandler) -> None:
        self.connections += 1
        sent_at: list[float] = []
        self.sent_at = sent_at
        handler.send_response(200)
        handler.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        handler.end_headers()
        head = b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(self.jpeg)
        try:
            while not self.closing.is_set() and (self.limit is None or len(sent_at) < self.limit):
                sent_at.append(time.monotonic())  # before: the client may read it at once
                handler.wfile.write(head + self.jpeg + b"\r\n")
                handler.wfile.flush()
                time.sleep(self.interval)
        except OSError:  # the client went away
            return
        if self.shutdown_after:
            self.stop()

    def stop(self) -> None:
        self.closing.set()
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def serve(jpeg: bytes) -> Iterator:
    servers: list[MjpegServer] = []

    def start(**kwargs: object) -> MjpegServer:
        servers.append(MjpegServer(jpeg, **kwargs))
        return servers[-1]

    yield start
    for server in servers:
        if not server.closing.is_set():
            server.stop()


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def live_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "monodist-live" and t.is_alive()]


def write_clip(path: Path, n: int = 8, fps: float = 10.0) -> Path:
    image = cv2.resize(cv2.imread(str(KITTI_PNG)), (310, 94), interpolation=cv2.INTER_AREA)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (310, 94))
    for i in range(n):
        writer.write(np.roll(image, 4 * i, axis=1))
    writer.release()
    return path


# ---------------------------------------------------------------------------------------------
# What counts as live, names


def test_which_specs_are_live(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for spec in (
        "-",
        "0",
        "12",
        "rtsp://cam/x",
        "RTSP://cam",
        "http://h/s",
        "https://h",
        "rtmp://h",
    ):
        assert is_live(spec), spec
    for spec in ("clip.mp4", "ftp://h/x", "0.5", "http:/h", "", Path("0")):
        assert not is_live(spec), spec
    # A folder named like a camera index (KITTI tracking sequences: 0000, 0001) is the folder.
    monkeypatch.chdir(tmp_path)
    (tmp_path / "0000").mkdir()
    cv2.imwrite(str(tmp_path / "0000" / "000000.png"), np.zeros((8, 8, 3), np.uint8))
    assert not is_live("0000")
    assert isinstance(open_source("0000"), ImageSequenceSource)


def test_names_and_stems() -> None:
    assert (
        display_name("rtsp://admin:secret@10.0.0.5:554/live")
        == "rtsp://admin:***@10.0.0.5:554/live"
    )
    assert display_name("rtsp://admin@cam/live") == "rtsp://admin@cam/live"
    assert display_name("http://h/a:b") == "http://h/a:b"
    assert live_stem("-") == "stdin"
    assert live_stem("0") == "camera0"
    assert live_stem("http://127.0.0.1:8080/stream") == "stream"
    assert live_stem("http://h/cams/front.mjpg?x=1") == "front"
    assert live_stem("rtsp://cam.local:554/") == "cam.local"
    assert live_stem("rtsp://[::1]/a b") == "a_b"


# ---------------------------------------------------------------------------------------------
# Timestamps and the buffer between reader and pipeline


def test_clock_uses_stream_times_from_zero_and_never_goes_back() -> None:
    wall = iter([100.0, 100.5, 101.0, 101.5, 102.0, 103.0])
    clock = StreamClock(fps=10.0, now=lambda: next(wall))
    assert clock(5000.0) == 0.0  # stream times, counted from the first frame
    assert clock(5000.04) == pytest.approx(0.04)
    assert clock(4000.0) == pytest.approx(0.14)  # went back: one nominal frame after the last
    assert clock(4000.04) == pytest.approx(0.18)  # and the stream's steps go on from there
    clock.rebase()  # a reconnect: the new stream's first frame lands on the wall clock
    assert clock(0.0) == pytest.approx(2.0)
    assert clock(None) == pytest.approx(3.0)  # no timestamp: the wall clock


def test_clock_without_stream_times_is_wall_clock() -> None:
    wall = iter([7.0, 7.25, 7.25, 7.5])
    clock = StreamClock(fps=4.0, now=lambda: next(wall))
    assert [clock(None) for _ in range(4)] == [0.0, 0.25, 0.5, 0.5 + 0.25]  # equal -> +1/fps


def item(index: int) -> object:
    return SimpleNamespace(index=index)


def test_realtime_buffer_keeps_the_newest_and_counts_the_rest() -> None:
    stop = threading.Event()
    buffer = FrameBuffer(realtime=True)
    for i in range(5):
        buffer.put(item(i), stop)  # type: ignore[arg-type]
    assert buffer.get().index == 4  # type: ignore[union-attr]
    assert buffer.dropped == 4
    buffer.put(item(5), stop)  # type: ignore[arg-type]
    buffer.finish(None)
    assert buffer.get().index == 5  # type: ignore[union-attr]  # frames first, then the end
    assert buffer.get().error is None  # type: ignore[union-attr]


def test_fifo_buffer_applies_back_pressure() -> None:
    stop = threading.Event()
    buffer = FrameBuffer(realtime=False, size=2)
    done = threading.Event()

    def produce() -> None:
        for i in range(4):
            buffer.put(item(i), stop)  # type: ignore[arg-type]
        done.set()

    threading.Thread(target=produce, daemon=True).start()
    assert not done.wait(0.3)  # two in, the third waits for room
    assert [buffer.get().index for _ in range(4)] == [0, 1, 2, 3]  # type: ignore[union-attr]
    assert done.wait(2) and buffer.dropped == 0


# ---------------------------------------------------------------------------------------------
# Real streams


def test_mjpeg_over_http(serve) -> None:
    server = serve(interval=0.02)
    source = open_source(server.url, max_frames=5, live=QUICK)
    assert isinstance(source, LiveSource)
    assert (source.kind, source.stem, source.name) == ("live", "stream", server.url)
    frames = list(source)
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert all(f.image.shape == (94, 310, 3) and f.image.dtype == np.uint8 for f in frames)
    # MJPEG carries no timestamps (FFmpeg would invent 25 fps): the wall clock, from 0.
    times = [f.time_s for f in frames]
    assert times[0] == 0.0 and all(b > a for a, b in itertools.pairwise(times))
    assert 0.04 < times[-1] < 2.0
    assert (source.dropped, source.skipped) == (0, [])
    assert not live_threads()  # the reader stopped with the iteration


def test_realtime_drops_frames_and_bounds_latency(serve) -> None:
    def latencies(realtime: bool) -> tuple[list[float], LiveSource]:
        server = serve(interval=0.01)
        source = open_source(server.url, max_frames=10, live=LiveOptions(realtime=realtime))
        lags = []
        for frame in source:
            lags.append(time.monotonic() - server.sent_at[frame.index])
            time.sleep(0.1)  # a consumer 10x slower than the stream
        return lags, source  # type: ignore[return-value]

    lags, source = latencies(realtime=True)
    assert source.dropped > 20  # about 9 of every 10 frames
    assert max(lags) < 0.3, lags
    assert source.frames_read == 10
    lags, source = latencies(realtime=False)
    assert source.dropped == 0
    assert lags[-1] > 0.5, lags  # every frame in order: the queue fills, latency grows


def test_reconnects_and_goes_on(serve, caplog: pytest.LogCaptureFixture) -> None:
    server = serve(interval=0.01, limit=3)  # each connection closes after 3 frames
    source = open_source(server.url, max_frames=7, live=QUICK)
    with caplog.at_level(logging.WARNING, logger="monodist"):
        frames = list(source)
    assert [f.index for f in frames] == list(range(7))  # numbers go on across reconnects
    times = [f.time_s for f in frames]
    assert all(b > a for a, b in itertools.pairwise(times))
    # Two losses, each back at the first attempt (a third may start as the consumer stops).
    assert source.reconnects >= 2 and server.connections >= 3
    warnings = [r.getMessage() for r in caplog.records if "reconnecting" in r.getMessage()]
    assert len(warnings) >= 2 and all("attempt 1 of 2" in w for w in warnings), warnings


def test_stream_lost_after_the_reconnects(serve, caplog: pytest.LogCaptureFixture) -> None:
    server = serve(interval=0.01, limit=4, shutdown_after=True)
    source = open_source(server.url, live=QUICK)
    frames = []
    with (
        caplog.at_level(logging.WARNING, logger="monodist"),
        pytest.raises(MonodistError) as error,
    ):
        frames.extend(source)
    assert len(frames) == 4  # the frames before the loss were delivered
    message = str(error.value)
    assert message.startswith(f"{server.url}: stream lost: ")
    assert "2 reconnect attempts" in message and "Connection refused" in message
    assert "\n" not in message
    attempts = [r.getMessage() for r in caplog.records if "reconnecting" in r.getMessage()]
    assert [a.split("(attempt ")[1] for a in attempts] == ["1 of 2)", "2 of 2)"]
    assert "in 0.1 s" in attempts[1]  # the back-off doubled
    assert not live_threads()


def test_a_file_on_a_web_server_ends_instead_of_reconnecting(
    tmp_path: Path, jpeg: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    (tmp_path / "clip.mjpeg").write_bytes(jpeg * 6)  # no duration, but a Content-Length

    class Files(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), partial(Files, directory=tmp_path))
    threading.Thread(target=httpd.serve_forever, args=(0.05,), daemon=True).start()
    try:
        url = f"http://127.0.0.1:{httpd.server_address[1]}/clip.mjpeg"
        with caplog.at_level(logging.WARNING, logger="monodist"):
            frames = list(open_source(url, live=QUICK))
    finally:
        httpd.shutdown()
        httpd.server_close()
    assert len(frames) == 6
    assert not [r for r in caplog.records if "reconnecting" in r.getMessage()]


def test_pipeline_keeps_frames_of_a_lost_stream_and_reports_drops(serve, tmp_path: Path) -> None:
    def slow_detector(image: np.ndarray) -> Detections:
        time.sleep(0.05)
        return Detections.empty(FAKE_NAMES)

    calibration = CalibrationSource.from_options(hfov=60.0)
    server = serve(interval=0.005, limit=60, shutdown_after=True)
    options = LiveOptions(realtime=True, reconnects=1, backoff_s=0.05, timeout_s=2.0)
    summary = run(
        [server.url],
        slow_detector,
        calibration,
        get_method("pinhole"),
        [CsvSink(tmp_path / "d.csv")],
        progress=False,
        live=options,
    )
    report = summary.sources[0]
    assert report.frames >= 2 and report.dropped > 0
    assert "stream lost" in report.error
    assert summary.exit_code == 1  # frames kept, the source failed
    assert f"; {report.dropped} dropped (--realtime)" in summary.line()
    assert not live_threads()


def test_ctrl_c_stops_the_reader_and_releases_the_stream(serve, tmp_path: Path) -> None:
    class InterruptThird(Sink):
        def __init__(self) -> None:
            self.n = 0

        def write(self, result: object) -> None:
            self.n += 1
            if self.n == 3:
                raise KeyboardInterrupt

    server = serve(interval=0.01)
    csv_sink = CsvSink(tmp_path / "d.csv")
    summary = run(
        [server.url],
        lambda image: Detections.empty(FAKE_NAMES),
        CalibrationSource.from_options(hfov=60.0),
        get_method("pinhole"),
        [csv_sink, InterruptThird()],
        progress=False,
        live=QUICK,
    )
    assert summary.interrupted and summary.exit_code == 130
    assert summary.frames == 2 and csv_sink.frames == 3
    assert not live_threads()


# ---------------------------------------------------------------------------------------------
# stdin


def test_stdin_in_process(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = write_clip(tmp_path / "clip.mp4").read_bytes()
    monkeypatch.setattr(
        sys,
        "stdin",
        # a BufferedReader, as sys.stdin.buffer is: the emptiness check peeks and takes nothing
        SimpleNamespace(isatty=lambda: False, buffer=io.BufferedReader(io.BytesIO(data))),
    )
    source = open_source("-")
    assert (source.stem, source.fps) == ("stdin", 10.0)
    frames = list(source)  # end of file is the end: no reconnect
    assert [f.index for f in frames] == list(range(8))
    assert [f.time_s for f in frames] == pytest.approx([i / 10 for i in range(8)])  # the stream's


def test_empty_or_terminal_stdin_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    empty = SimpleNamespace(isatty=lambda: False, buffer=io.BufferedReader(io.BytesIO(b"")))
    monkeypatch.setattr(sys, "stdin", empty)
    with pytest.raises(MonodistError, match=r"^-: cannot open stream: standard input is empty"):
        open_source("-")
    monkeypatch.setattr(sys, "stdin", SimpleNamespace(isatty=lambda: True))
    with pytest.raises(MonodistError, match="terminal"):
        open_source("-")


def test_detect_from_a_pipe(tmp_path: Path, model: Path) -> None:
    data = write_clip(tmp_path / "clip.mp4").read_bytes()
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "monodist", "detect", "-", "--hfov", "60", "--max-frames", "5",
         "--model", str(model), "--out", str(out), "--no-frames", "--quiet"],
        input=data, capture_output=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr.decode()
    with (out / "detections.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["source"] for r in rows} == {"-"}
    assert sorted({int(r["frame"]) for r in rows}) == [0, 1, 2, 3, 4]
    assert sorted({float(r["time_s"]) for r in rows}) == [0.0, 0.1, 0.2, 0.3, 0.4]


# ---------------------------------------------------------------------------------------------
# Opening errors: one line, exit 2, nothing written, fast


def test_unreachable_url_is_one_line_exit_2_and_writes_nothing(tmp_path: Path, model: Path) -> None:
    url = f"http://127.0.0.1:{closed_port()}/x"
    out = tmp_path / "run"
    started = time.monotonic()
    result = CliRunner().invoke(
        app, ["detect", url, "--hfov", "60", "--model", str(model), "--out", str(out)]
    )
    assert time.monotonic() - started < 10
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert lines == [f"error: {url}: cannot open stream: Connection refused"], result.stderr
    assert not out.exists()


def test_silent_host_times_out() -> None:
    with socket.socket() as listener:  # accepts connections, never answers
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        url = f"http://127.0.0.1:{listener.getsockname()[1]}/x"
        started = time.monotonic()
        with pytest.raises(MonodistError, match=r"cannot open stream: no data for 0.5 s"):
            open_source(url, live=LiveOptions(timeout_s=0.5))
        assert time.monotonic() - started < 5


def test_missing_camera_is_one_line() -> None:
    with pytest.raises(MonodistError, match=r"^97: cannot open camera: no such camera"):
        open_source("97")


def test_stream_above_the_pixel_limit(serve) -> None:
    server = serve()
    with pytest.raises(MonodistError, match=r"310x94 pixels .* above the limit"):
        open_source(server.url, max_pixels=10_000)


def test_without_pyav_the_error_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "av", None)  # import av -> ImportError
    with pytest.raises(MonodistError, match="needs PyAV, which is not installed: pip install av"):
        open_source(f"http://127.0.0.1:{closed_port()}/x")


def _default_sigint() -> None:
    # A shell without job control (CI, nohup ... &) starts jobs with SIGINT ignored, and Python
    # keeps an inherited SIG_IGN (no KeyboardInterrupt): give the child the terminal's default.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.skipif(sys.platform == "win32", reason="SIGINT to a child process")
def test_ctrl_c_on_a_live_stream_finalises_outputs(serve, tmp_path: Path, model: Path) -> None:
    pytest.importorskip("av")
    server = serve(interval=0.02)
    out = tmp_path / "run"
    # Output to files, not pipes: a pipe nobody reads while we wait could fill and stall the
    # child in a write, which would look like a hang on Ctrl-C.
    log_out, log_err = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with log_out.open("wb") as stdout_file, log_err.open("wb") as stderr_file:
        proc = subprocess.Popen(
            [sys.executable, "-m", "monodist", "detect", server.url, "--hfov", "60", "--model",
             str(model), "--out", str(out), "--save-video", "--no-frames", "--quiet"],
            stdout=stdout_file, stderr=stderr_file, preexec_fn=_default_sigint,
            # on a hang, SIGABRT below makes faulthandler print every thread's stack
            env={**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONFAULTHANDLER": "1"},
        )  # fmt: skip
        csv_path = out / "detections.csv"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if csv_path.is_file() and len(csv_path.read_text().splitlines()) > 6:
                break
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)
            proc.wait(10)
            pytest.fail(f"no exit 60 s after SIGINT; its threads: {log_err.read_text()[-6000:]}")
    stdout, stderr = log_out.read_text(), log_err.read_text()
    assert proc.returncode == 130, stderr
    assert stdout.startswith("interrupted: ")
    frames = int(stdout.split(" frame")[0].split()[-1])
    assert frames >= 2  # 3 in the CSV; the signal may land while later sinks write the third
    cap = cv2.VideoCapture(str(out / "stream.mp4"))  # finalised: it opens and plays
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) >= frames - 1
    cap.release()
