"""Progress on the console: a line per stage, a bar per stage, a closing line with the rate.

What ``acslwl-run`` (``output.progress=true``) and ``acslwl_jax.run(progress=True)`` show on stderr:

* a line when a stage starts: ``phase 1: 1,024 seeds x 20,000 random steps (compiling, then running)``,
  ``phase 2: 1,024 seeds x up to 10 epochs = 10,240 seed-epochs; the first call compiles``;
* a line for every status event a stage reports (a ``progress(done, total, text)`` call with
  ``done == 0`` or a text starting with "compiling"), shown once per text;
* a bar per stage counting the stage's real unit (phase 1: seeds; phase 2: seed-epochs), so its rate
  reads seed-epochs/s, with the engine's text (``seeds 0-1023 epoch 3/10``) beside it (in lines
  mode the rate and the ETA leave out the first call, which includes the compile);
* a closing line: ``phase 2: done, 10,240 seed-epochs in 52.1 s (197 seed-epochs/s)``.

Modes (``ACSLWL_PROGRESS``): ``bar`` (tqdm; the default on a terminal), ``lines`` (no bar: a line at
every 10 % of a stage, for logs and for the joblib launcher's workers, whose bars would garble one
stream; the default when stderr is not a terminal) and ``off``. In a sweep every line starts with the
job (``job 3/6: ...``). This is the Hydra edge's printer: the library below :mod:`acslwl_jax.api`
reports progress only through the ``progress(done, total, text)`` callables it is given.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable

MODES = ("bar", "lines", "off")
ENV = "ACSLWL_PROGRESS"
LINES = 10  # lines mode: a line at every tenth of a stage


def default_mode(stream=None) -> str:
    """``ACSLWL_PROGRESS`` when set to a mode, else ``bar`` on a terminal and ``lines`` otherwise."""
    mode = os.environ.get(ENV, "").strip().lower()
    if mode in MODES:
        return mode
    stream = sys.stderr if stream is None else stream
    try:
        return "bar" if stream.isatty() else "lines"
    except (AttributeError, ValueError):
        return "lines"


def _duration(seconds: float) -> str:
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.1f} s"
    m, s = divmod(int(round(seconds)), 60)
    return f"{m} min {s:02d} s" if m < 60 else f"{m // 60} h {m % 60:02d} min"


class Progress:
    """The console printer of one job's progress (see the module docstring).

    Args:
      mode: ``bar``, ``lines`` or ``off`` (default :func:`default_mode`).
      prefix: text before every line (e.g. ``"job 3/6: "``).
      stream: where to write (default stderr).
    """

    def __init__(self, mode: str | None = None, prefix: str = "", stream=None) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.mode = default_mode(self.stream) if mode is None else mode
        if self.mode not in MODES:
            raise ValueError(f"progress mode must be one of {', '.join(MODES)}, got {mode!r}")
        self.prefix = prefix
        self._bar = None

    def line(self, text: str) -> None:
        """One line of text (above a bar that is running)."""
        if self.mode == "off":
            return
        text = f"{self.prefix}{text}"
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def stage(self, name: str, total: int, unit: str, start: str | None = None) -> Callable:
        """A callable ``progress(done, total_units, text)`` for one stage of ``total`` units of ``unit``.

        The engine reports ``done`` of its own ``total_units`` (chunk x epoch calls); they are scaled to
        ``total`` (seeds, seed-epochs). ``done is None`` closes the stage (the closing line); a call with
        ``done == 0`` or a text starting with "compiling" is a status line. ``start`` is the stage's
        opening line (default ``"<name>: <total> <unit>s"``).
        """
        t0 = time.perf_counter()
        state = {"shown": set(), "tick": 0, "n": 0, "text": ""}
        self.line(start or f"{name}: {total:,} {unit}s")

        def update(done, total_units, text=None):
            if self.mode == "off":
                return
            if done is None:
                if self._bar is not None:
                    self._bar.close()
                    self._bar = None
                now = time.perf_counter()
                wall = now - t0
                if state["n"]:
                    text = (f"{name}: done, {state['n']:,} {unit}s in {_duration(wall)} "
                            f"({state['n'] / max(wall, 1e-9):,.3g} {unit}s/s")
                    n0, t1 = state.get("first", (state["n"], now))
                    last = state.get("last", now)
                    if state["n"] > n0 and last > t1:
                        text += f"; {(state['n'] - n0) / (last - t1):,.3g} {unit}s/s after the first call"
                    self.line(text + ")")
                return
            text = "" if text is None else str(text)
            if done == 0 or text.lower().startswith("compiling"):
                if text and text not in state["shown"]:
                    state["shown"].add(text)
                    self.line(f"{name}: {text}")
                return
            n = total if not total_units else min(total, round(total * done / total_units))
            now = time.perf_counter()
            state["n"], state["text"], state["last"] = n, text, now
            state.setdefault("first", (n, now))  # the first call includes the compile: rates start after it
            if self.mode == "bar":
                if self._bar is None:
                    from tqdm.auto import tqdm

                    self._bar = tqdm(total=total, desc=f"{self.prefix}{name}", unit=unit, file=self.stream,
                                     leave=False, dynamic_ncols=True)
                self._bar.set_postfix_str(text, refresh=False)
                self._bar.update(n - self._bar.n)
            elif int(n * LINES / total) > state["tick"] or (n == total and state["tick"] < LINES):
                state["tick"] = int(n * LINES / total)
                n0, t1 = state["first"]
                if n == n0:  # the first call includes the compile: no rate from it
                    self.line(f"{name}: {100 * n / total:3.0f} % ({n:,}/{total:,} {unit}s; the first call, compile "
                              f"included, took {_duration(now - t0)}) {text}")
                    return
                rate = (n - n0) / max(now - t1, 1e-9)
                eta = (total - n) / rate if rate > 0 else 0.0
                self.line(f"{name}: {100 * n / total:3.0f} % ({n:,}/{total:,} {unit}s, {rate:,.3g} {unit}s/s, "
                          f"ETA {_duration(eta)}) {text}")

        return update
