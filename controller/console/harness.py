"""A real service, a real console and a real browser, for the browser tests, the latency bench
and the README's screenshots.

* :func:`start_service` -- ``shaketable serve`` as a child process, on ``ipc://`` endpoints in
  a private folder (local by the protocol's rule, and no port to collide with);
* :func:`start_console` -- ``shaketable console`` as a child process on a free loopback port;
* :func:`launch_chromium` -- Debian's Chromium under Playwright (never a downloaded browser),
  headless, with a fresh profile and nothing that reaches the network.

Every process started here is stopped by the returned handle's ``close()``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

CHROMIUM = os.environ.get("SHAKETABLE_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync")


def chromium_missing() -> str | None:
    """Why the browser cannot run here, or None when it can."""
    if not Path(CHROMIUM).is_file():
        return f"{CHROMIUM} is not installed (./run installs Debian's chromium when run as root)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright package is not installed (pip install -e '.[test]')"
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _toml(sections: dict[str, dict[str, Any]]) -> str:
    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        return repr(v)

    lines = []
    for name, table in sections.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


class Process:
    """A child process with its log file; ``close()`` ends it (SIGTERM, then SIGKILL)."""

    def __init__(self, argv: list[str], log_path: Path, cwd: Path):
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT, cwd=cwd)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for(self, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while text not in self.log():
            if self.proc.poll() is not None:
                raise RuntimeError(f"process exited ({self.proc.returncode}):\n{self.log()[-3000:]}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"no {text!r} after {timeout_s} s:\n{self.log()[-3000:]}")
            time.sleep(0.05)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()


class Service(Process):
    """``shaketable serve`` with ``command``/``telemetry`` endpoints and its recording folder."""

    def __init__(self, folder: Path, sections: dict[str, dict[str, Any]]):
        folder.mkdir(parents=True, exist_ok=True)
        self.command = f"ipc://{folder}/cmd.ipc"
        self.telemetry = f"ipc://{folder}/tel.ipc"
        self.recording_dir = folder / "runs"
        cfg = {"loop": {"rate_hz": 1000, "clock": "lockstep"}, "driver": {"backend": "sim"},
               "recording": {"dir": str(self.recording_dir)}, "logging": {"format": "json"}}
        for name, table in sections.items():
            cfg.setdefault(name, {}).update(table)
        cfg["operator"] = {**cfg.get("operator", {}), "command_endpoint": self.command,
                           "telemetry_endpoint": self.telemetry}
        config = folder / "service.toml"
        config.write_text(_toml(cfg))
        super().__init__([sys.executable, "-m", "controller.cli", "serve", "--config", str(config)],
                         folder / "serve.log", folder)


def start_service(folder: Path, sections: dict[str, dict[str, Any]], timeout_s: float = 60.0) -> Service:
    svc = Service(folder, sections)
    try:
        svc.wait_for("service_ready", timeout_s)
    except BaseException:
        svc.close()
        raise
    return svc


class ConsoleProcess(Process):
    def __init__(self, folder: Path, service: Service, extra: list[str] | None = None):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}/"
        super().__init__([sys.executable, "-m", "controller.cli", "console", "--service", service.command,
                          "--telemetry", service.telemetry, "--listen", f"127.0.0.1:{self.port}",
                          *(extra or [])], folder / "console.log", folder)


def start_console(folder: Path, service: Service, extra: list[str] | None = None,
                  timeout_s: float = 30.0) -> ConsoleProcess:
    con = ConsoleProcess(folder, service, extra)
    try:
        con.wait_for("console: serving", timeout_s)
    except BaseException:
        con.close()
        raise
    return con


@contextlib.contextmanager
def launch_chromium(viewport: tuple[int, int] = (1500, 1000)) -> Iterator[Any]:
    """A Playwright page in Debian's headless Chromium with a fresh profile."""
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="shaketable-chromium-")
    try:
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(
                profile, executable_path=CHROMIUM, headless=True, args=list(CHROMIUM_ARGS),
                viewport={"width": viewport[0], "height": viewport[1]})
            try:
                yield ctx.pages[0] if ctx.pages else ctx.new_page()
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)
