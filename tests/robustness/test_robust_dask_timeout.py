"""A Dask scheduler address that is not a Dask scheduler (issue 17, item 13).

An address that accepts TCP and never answers hung `evaluate` forever
(`distributed.Client(timeout=...)` bounds the TCP connect, not the handshake read); one
that answers HTTP made distributed read "HTTP/1.1" as a frame length and try to allocate
3 EiB (MemoryError, exit 1). Both are an ExecutorError within the connect timeout now.
Each server is a plain socket server in a thread of this process.
"""

from __future__ import annotations

import socket
import threading
import time

import pytest

pytest.importorskip("distributed", reason="distributed (the optional Dask extra) is not installed")

from loopwatch.errors import LoopwatchError  # noqa: E402
from loopwatch.executors import DASK_CONNECT_TIMEOUT, DaskExecutor, ExecutorError, make_executor  # noqa: E402


class _Server:
    """Accepts connections on 127.0.0.1; ``answer`` is sent after the first bytes arrive (None: never)."""

    def __init__(self, answer: bytes | None):
        self.answer = answer
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.sock.settimeout(0.2)
        self.address = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.accepted = 0
        self._stop = threading.Event()
        self._conns: list[socket.socket] = []
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            self.accepted += 1
            self._conns.append(conn)
            if self.answer is not None:
                conn.settimeout(2.0)
                try:
                    conn.recv(65536)
                    conn.sendall(self.answer)
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for c in self._conns:
            c.close()
        self.sock.close()


@pytest.fixture
def silent_server():
    server = _Server(answer=None)
    yield server
    server.close()


@pytest.fixture
def http_server():
    server = _Server(answer=b"HTTP/1.1 200 OK\r\nContent-Type: text/html\r\nContent-Length: 2\r\n"
                            b"Connection: close\r\n\r\nok")
    yield server
    server.close()


def test_an_address_that_accepts_tcp_and_never_answers_is_an_executor_error_within_the_timeout(silent_server):
    start = time.monotonic()
    with pytest.raises(ExecutorError) as info:
        with DaskExecutor(silent_server.address, connect_timeout=1.0):
            pass
    elapsed = time.monotonic() - start
    assert silent_server.accepted >= 1  # it did get past the TCP connect
    assert elapsed < 1.0 + 4.0
    message = str(info.value)
    assert message.startswith(f"scheduler {silent_server.address}: no Dask handshake within 1 s")
    assert "DASK_CONNECT_TIMEOUT" in message
    assert isinstance(info.value, LoopwatchError)


def test_an_address_that_answers_http_is_an_executor_error_not_a_memory_error(http_server):
    start = time.monotonic()
    with pytest.raises(ExecutorError) as info:
        with make_executor(jobs=1, scheduler=http_server.address):
            pass
    assert time.monotonic() - start < DASK_CONNECT_TIMEOUT
    message = str(info.value)
    assert message.startswith(f"scheduler {http_server.address}: the address answered, but not as a Dask scheduler")
    assert len(message) < 400


def test_a_closed_port_is_a_cannot_connect_error():
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    address = f"tcp://127.0.0.1:{sock.getsockname()[1]}"
    sock.close()  # nothing listens there now
    with pytest.raises(ExecutorError, match=r"^scheduler tcp://127\.0\.0\.1:\d+: (cannot connect|no Dask handshake)"):
        with DaskExecutor(address, connect_timeout=1.0):
            pass


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), float("inf"), "20s"])
def test_a_connect_timeout_that_is_not_a_positive_finite_number_is_refused(bad):
    with pytest.raises(ExecutorError, match="connect_timeout: expected a finite number of seconds > 0"):
        DaskExecutor("tcp://127.0.0.1:8786", connect_timeout=bad)


def test_a_real_scheduler_still_connects_and_runs_jobs_within_the_bound():
    import distributed

    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None, silence_logs=40) as cluster:
        with DaskExecutor(cluster.scheduler_address, connect_timeout=10.0) as executor:
            results = dict(executor.run(abs, [-3, 4, -5]))
    assert results == {0: 3, 1: 4, 2: 5}


def test_the_evaluate_command_exits_2_on_an_http_address(tmp_path, capsys, http_server):
    from shared_paths import CONFIGS
    from robust_support import assert_one_line_error
    from loopwatch.cli import main

    scenario = tmp_path / "s.toml"
    scenario.write_text('[scenario]\nname = "s"\n[[recordings]]\nname = "f"\n')
    out = tmp_path / "eval"
    assert_one_line_error(capsys, main(["evaluate", "--configs", str(CONFIGS / "paper.toml"), "--scenarios",
                                        str(scenario), "--out", str(out), "--scheduler", http_server.address]),
                          f"--scheduler {http_server.address}", "not as a Dask scheduler")
