"""Load an HTML file in headless Chromium: the DOM after scripts ran, and the console messages.

Chromium (Debian's ``/usr/bin/chromium``) runs once per page with a fresh profile, no network
services, ``--virtual-time-budget`` (the page's load event and timers run before the dump) and
``--dump-dom``. Console output comes from ``--enable-logging=stderr --v=0``: every
``console.*`` call, uncaught exception and Content-Security-Policy violation is logged to stderr as
``[pid:tid:date:INFO:CONSOLE:line] "message", source: url (line)`` — with the same INFO level
whatever the message's level, so :func:`render_in_chromium` returns all of them and a test of a
page that should log nothing asserts the list is empty.

A missing Chromium is a test failure, never a skip: ``.ci/run`` installs it
(``apt-get install chromium``).
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

__all__ = ["CHROMIUM", "render_in_chromium", "require_chromium"]

CHROMIUM = os.environ.get("GRASPFORGE_CHROMIUM", "/usr/bin/chromium")

# one console message: the text is between the first '"' after "CONSOLE...]" and the last
# '", source: ' of the entry (messages may span lines and contain quotes)
_CONSOLE = re.compile(r"CONSOLE(?::\d+|\(\d+\))?\] \"(?P<msg>.*?)\", source: (?P<src>\S*) \((?P<line>\d+)\)$",
                      re.DOTALL | re.MULTILINE)


def require_chromium() -> str:
    """The Chromium executable, or an AssertionError (a failure, not a skip) saying how to get it."""
    exe = CHROMIUM if os.access(CHROMIUM, os.X_OK) else shutil.which("chromium")
    if not exe:
        raise AssertionError(f"Chromium is not installed ({CHROMIUM} not found): the report tests need "
                             "a headless browser. .ci/run installs it (apt-get install -y chromium).")
    return exe


def render_in_chromium(html_path: str | Path, *, budget_ms: int = 5000,
                       timeout_s: float = 90.0) -> tuple[str, list[str]]:
    """Open ``html_path`` in headless Chromium and return ``(dom, console)``.

    Parameters
    ----------
    html_path : str or Path
        A local HTML file (opened as a ``file://`` URL).
    budget_ms : int
        Virtual time the page gets before the DOM is dumped (load event, timers).
    timeout_s : float
        Wall-clock limit of the browser process.

    Returns
    -------
    dom : str
        ``document.documentElement.outerHTML`` after the budget.
    console : list of str
        Every console message, uncaught exception and CSP violation, as
        ``"message (source:line)"``, in order.
    """
    exe = require_chromium()
    url = Path(html_path).resolve().as_uri()
    with tempfile.TemporaryDirectory(prefix="gf-chromium-") as profile:
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               "--disable-dev-shm-usage", "--disable-extensions", "--mute-audio",
               f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0",
               f"--virtual-time-budget={int(budget_ms)}", "--dump-dom", url]
        env = dict(os.environ, HOME=profile)  # crash reports and caches stay in the temporary profile
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env,
                                  stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired as exc:
            raise AssertionError(f"chromium did not finish within {timeout_s:.0f} s on {url}: "
                                 f"{(exc.stderr or b'')[-2000:]!r}") from None
    if proc.returncode != 0 or "<html" not in proc.stdout.lower():
        raise AssertionError(f"chromium failed on {url} (exit {proc.returncode}); stderr tail:\n"
                             f"{proc.stderr[-3000:]}")
    console = [f"{m['msg']} ({m['src']}:{m['line']})" for m in _CONSOLE.finditer(proc.stderr)]
    return proc.stdout, console
