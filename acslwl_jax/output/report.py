"""Documents generated from runs: the runs behind a doc, and the markdown written from their summaries.

The generators in ``scripts/`` (``readme_results.py``, ``reproduction.py``, ``operating_region.py``,
``phase_diagram.py``, ...) are thin drivers over this module, so that no number in a doc is typed by
hand and no two generators format or run things differently:

* :func:`ensure_run` runs ``acslwl-run`` (``python -m acslwl_jax.cli``, as a subprocess: the same code
  path as a user's run) into a run directory unless that directory is finished and intact (its
  ``DONE`` verified against its manifest, :func:`acslwl_jax.output.store.check_done`); a directory
  that is unfinished, or finished with another configuration, is left to the CLI's resume rules.
  The drivers read a finished run with the public loader, ``acslwl_jax.load_run``, or only its
  verified summary (:func:`read_summary`).
* :func:`replace_blocks` / :func:`write_blocks` replace the text between
  ``<!-- BEGIN GENERATED: name -->`` and ``<!-- END GENERATED: name -->`` markers of a markdown file,
  leaving the prose around them alone.
* :func:`md_table`, :func:`rate_text`, :func:`claim_stat`, :func:`claim_cell` format tables, rates and
  claim verdicts (``summary.json["claims"]`` / ``["claims_first"]``, scored by
  :mod:`acslwl_jax.output.claims`: nothing here decides a verdict).
* :func:`default_run_section` renders README's "What the default run shows" from one run's
  ``summary.json``.

Nothing here prints: :func:`ensure_run` reports through an optional ``log`` callable.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import re
import subprocess
import sys
from collections.abc import Callable, Mapping, Sequence

import pandas as pd

from acslwl_jax.output import claims as claims_lib
from acslwl_jax.output import store

#: The checkout (or installed tree) that holds this package: a subprocess run imports this code.
PACKAGE_ROOT = pathlib.Path(__file__).resolve().parents[2]
#: What every generator's run adds to its overrides (no progress bar in a captured subprocess).
QUIET = ("output.progress=false",)

BLOCK = re.compile(
    r"(<!-- BEGIN GENERATED: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- END GENERATED: (?P=name) -->)", re.S)


class RunFailed(RuntimeError):
    """``acslwl-run`` exited non-zero for a generator's run (the message holds the end of its stderr)."""


# ----------------------------------------------------------------------------------------------
# Runs


def cli_env(base: Mapping[str, str] | None = None) -> dict:
    """The environment of a generator's ``acslwl-run``: ``base`` (default ``os.environ``) with this
    package's root first on ``PYTHONPATH`` (the subprocess runs this checkout), a persistent JAX
    compilation cache (``JAX_COMPILATION_CACHE_DIR``, default ``$ACSLWL_REPRO_CACHE`` or
    ``~/.cache/acslwl-jax-repro``) and ``HYDRA_FULL_ERROR=1``; values already set are kept."""
    env = dict(os.environ if base is None else base)
    path = env.get("PYTHONPATH", "")
    if str(PACKAGE_ROOT) not in path.split(os.pathsep):
        env["PYTHONPATH"] = str(PACKAGE_ROOT) + (os.pathsep + path if path else "")
    cache = env.get("ACSLWL_REPRO_CACHE", str(pathlib.Path.home() / ".cache" / "acslwl-jax-repro"))
    env.setdefault("JAX_COMPILATION_CACHE_DIR", cache)
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    env.setdefault("HYDRA_FULL_ERROR", "1")
    return env


def command_text(overrides: Sequence[str], out_dir: str | os.PathLike | None = None) -> str:
    """The shell command of a run as a doc prints it: ``acslwl-run OVERRIDES output.dir=OUT``, an
    override holding ``[``, ``]`` or ``,`` double-quoted."""
    args = [*overrides, *([f"output.dir={out_dir}"] if out_dir is not None else [])]
    return "acslwl-run " + " ".join(f'"{a}"' if any(c in a for c in "[],") else a for a in args)


def is_done(out_dir: os.PathLike) -> bool:
    """True when ``out_dir`` holds a finished run whose files match its ``DONE`` manifest.

    Raises:
      store.Damaged: ``DONE`` exists but a file is missing or changed (never silently re-run or read).
    """
    if store.read_done(out_dir) is None:
        return False
    store.check_done(out_dir)
    return True


def read_summary(out_dir: os.PathLike) -> dict | None:
    """The ``summary.json`` of the finished run in ``out_dir``, its files first verified against
    ``DONE``'s manifest (:func:`is_done`); None when the directory holds no finished run. For the
    drivers that need only the summary (the tables: ``acslwl_jax.load_run``).

    Raises:
      store.Damaged: ``DONE`` exists but a file is missing or changed.
    """
    if not is_done(out_dir):
        return None
    return json.loads((pathlib.Path(out_dir) / "summary.json").read_text())


def ensure_run(out_dir: os.PathLike, overrides: Sequence[str], *, cwd: os.PathLike | None = None,
               env: Mapping[str, str] | None = None, log: Callable[[str], None] | None = None) -> bool:
    """Run ``acslwl-run OVERRIDES output.progress=false output.dir=OUT_DIR`` unless ``out_dir`` is done.

    Args:
      out_dir: the run directory (made absolute); overrides: the run's configuration overrides.
      cwd: the subprocess's working directory (default: the package root); env: its environment
        (default :func:`cli_env`); log: called with one line before and after a run.

    Returns:
      True when it ran, False when ``out_dir`` was finished and intact (:func:`is_done`).

    Raises:
      RunFailed: the CLI exited non-zero; store.Damaged: a finished directory that fails verification.
    """
    out = pathlib.Path(out_dir).resolve()
    say = log or (lambda _line: None)
    if is_done(out):
        say(f"{out}: finished run kept")
        return False
    out.parent.mkdir(parents=True, exist_ok=True)
    args = [sys.executable, "-m", "acslwl_jax.cli", *overrides, *QUIET, f"output.dir={out}"]
    say(command_text(overrides, out))
    proc = subprocess.run(args, cwd=cwd or PACKAGE_ROOT, env=cli_env() if env is None else dict(env),
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise RunFailed(f"acslwl-run failed for {out} (exit {proc.returncode}):\n{proc.stderr[-4000:]}")
    say(f"{out}: done")
    return True


# ----------------------------------------------------------------------------------------------
# Generated blocks of a markdown file


def replace_blocks(text: str, blocks: Mapping[str, str]) -> str:
    """``text`` with the body of every ``<!-- BEGIN GENERATED: name -->`` ... ``<!-- END GENERATED: name
    -->`` block named in ``blocks`` replaced by ``blocks[name]`` (its trailing white space cut to one
    newline); other blocks and the prose around them unchanged; a block ``text`` lacks is appended at
    its end, markers included."""
    seen = set()

    def sub(m):
        name = m.group("name")
        if name not in blocks:
            return m.group(0)
        seen.add(name)
        return f"{m.group(1)}{blocks[name].rstrip()}\n{m.group(4)}"

    text = BLOCK.sub(sub, text)
    for name, body in blocks.items():
        if name not in seen:
            text += f"\n<!-- BEGIN GENERATED: {name} -->\n{body.rstrip()}\n<!-- END GENERATED: {name} -->\n"
    return text


def read_block(text: str, name: str) -> str | None:
    """The body of the generated block ``name`` of ``text`` (None when there is none)."""
    for m in BLOCK.finditer(text):
        if m.group("name") == name:
            return m.group("body")
    return None


def write_blocks(doc: os.PathLike, blocks: Mapping[str, str], title: str = "") -> pathlib.Path:
    """:func:`replace_blocks` on the file ``doc`` (a missing file starts as ``title``), written
    atomically; returns its path."""
    doc = pathlib.Path(doc)
    text = doc.read_text() if doc.exists() else title
    doc.parent.mkdir(parents=True, exist_ok=True)
    store.atomic_write_bytes(doc, replace_blocks(text, blocks).encode())
    return doc


def section_parser(description: str, runs: os.PathLike, doc: os.PathLike, seeds: int = 1024):
    """The command line of a script that writes one generated section of a doc from its runs:
    ``--seeds`` (per run), ``--out`` (the runs' directory), ``--doc`` and ``--render-only`` (read the
    runs, run none). An ``argparse.ArgumentParser``."""
    import argparse

    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=seeds)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path(runs))
    parser.add_argument("--doc", type=pathlib.Path, default=pathlib.Path(doc))
    parser.add_argument("--render-only", action="store_true")
    return parser


def publish_section(doc: os.PathLike, name: str, df: pd.DataFrame, text: str, assets: str = "testbed") -> pathlib.Path:
    """Write a generated section: ``df`` as ``<doc's folder>/<assets>/<name>.csv`` and ``text`` as the
    doc's block ``name`` (:func:`write_blocks`); returns the doc's path."""
    doc = pathlib.Path(doc)
    folder = doc.parent / assets
    folder.mkdir(parents=True, exist_ok=True)
    df.to_csv(folder / f"{name}.csv", index=False)
    return write_blocks(doc, {name: text})


# ----------------------------------------------------------------------------------------------
# Formatting


def _cell(value) -> str:
    return str(value).replace("|", "\\|").replace("\n", " ")


def difference_lines(df: pd.DataFrame, metrics: Sequence[str]) -> list[str]:
    """Markdown bullets of the rows of a comparison table (``acslwl_jax.compare``) whose metric is in
    ``metrics``: ``- `B` - `A`, METRIC: +d [lo, hi] (Holm p = p)``; bumps as they are, proportions in
    percentage points."""
    lines = []
    for _, r in df[df.metric.isin(list(metrics))].iterrows():
        scale, unit = (1, "") if r.metric.startswith("bumps") else (100, " pp")
        lines.append(f"- `{r.b_label}` - `{r.a_label}`, {r.metric}: {scale * r['diff']:+.2f}{unit} "
                     f"[{scale * r.diff_lo:+.2f}, {scale * r.diff_hi:+.2f}] (Holm p = {r.p_holm:.2g})")
    return lines


def md_table(df: pd.DataFrame) -> str:
    """A GitHub markdown table of ``df`` (``|`` inside a cell escaped, newlines as spaces)."""
    cols = list(df.columns)
    lines = ["| " + " | ".join(_cell(c) for c in cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines)


def num(value, digits: int = 3) -> str:
    """``value`` to ``digits`` significant digits, ``–`` for None or a non-finite value."""
    if value is None or not math.isfinite(value):
        return "–"
    return f"{value:.{digits}g}"


def rate_text(r: Mapping | None, counts: bool = True) -> str:
    """A rate ``{rate, lo, hi, k, n}`` as ``12.3% [10.1, 14.8] (k/n)`` (Wilson 95 %), ``–`` when absent."""
    if not r or r.get("rate") is None or not math.isfinite(r["rate"]):
        return "–"
    tail = f" ({r['k']}/{r['n']})" if counts else ""
    return f"{100 * r['rate']:.1f}% [{100 * r['lo']:.1f}, {100 * r['hi']:.1f}]{tail}"


def claim_stat(c: Mapping | None) -> str:
    """A claim's statistic, 95 % interval and seeds: ``0.865 [0.843, 0.885] (n=1024)``."""
    if c is None:
        return "–"
    ci = "" if c.get("lo") is None or c.get("hi") is None else f" [{num(c['lo'])}, {num(c['hi'])}]"
    return f"{num(c.get('statistic'))}{ci} (n={c['n']})"


def claim_cell(c: Mapping | None, first: Mapping | None = None) -> str:
    """``**verdict**: statistic [lo, hi] (n=...)``, followed by ``; first: verdict`` when ``first`` (the
    same claim in ``claims_first``) is given; ``–`` for a missing claim."""
    if c is None:
        return "–"
    tail = f"; first: {first['verdict']}" if first else ""
    return f"**{c['verdict']}**: {claim_stat(c)}{tail}"


def by_id(claims: Sequence[Mapping] | None) -> dict[int, Mapping]:
    """A claims list (``summary["claims"]``) keyed by claim id."""
    return {c["id"]: c for c in claims or []}


def held(claims: Sequence[Mapping] | None) -> list[int]:
    """The ids of the claims that hold."""
    return [c["id"] for c in claims or [] if c["verdict"] == claims_lib.HOLDS]


def verdicts_table(summaries: Mapping[str, Mapping], label: Callable[[int], str] | None = None) -> pd.DataFrame:
    """One row per claim, one column per run (``name -> summary``): :func:`claim_cell` of the final
    claim with the first-epoch verdict after it."""
    label = label or (lambda cid: f"({cid}) {claims_lib.NAMES[cid]}")
    final = {n: by_id(s.get("claims")) for n, s in summaries.items()}
    first = {n: by_id(s.get("claims_first")) for n, s in summaries.items()}
    rows = []
    for cid in claims_lib.NAMES:
        row = {"claim": label(cid)}
        for n in summaries:
            row[f"`{n}`"] = claim_cell(final[n].get(cid), first[n].get(cid))
        rows.append(row)
    return pd.DataFrame(rows)


def learning_curve_table(curve: Mapping) -> pd.DataFrame:
    """``summary["learning_curve"]["epochs"]`` as a table: epoch, mean bumps [95 %], reach rate
    [Wilson 95 %], seeds still learning."""
    rows = []
    for e in curve.get("epochs") or []:
        b = e["bumps"]
        rows.append({"epoch": e["epoch"],
                     "bumps, mean [95 %]": f"{b['mean']:.2f} [{b['lo']:.2f}, {b['hi']:.2f}]",
                     "target reached": rate_text(e["reached"]),
                     "seeds still learning": rate_text(e["still_learning"])})
    return pd.DataFrame(rows)


def signed_interval(m: Mapping, scale: float = 1.0, digits: int = 2) -> str:
    """``value [lo, hi]`` of a ``{value, lo, hi}`` statistic, signed, times ``scale``; an undefined
    interval (one seed: ``lo``/``hi`` None in JSON, nan in memory) is written ``(no interval, n = 1)``."""
    f = lambda v: f"{scale * v:+.{digits}f}"  # noqa: E731
    if any(m.get(k) is None or m[k] != m[k] for k in ("lo", "hi")):  # None (JSON) or nan
        return f"{f(m['value'])} (no interval, n = {m.get('n', '?')})"
    return f"{f(m['value'])} [{f(m['lo'])}, {f(m['hi'])}]"


def _selection_text(sel: Mapping | None) -> str:
    """The stop-epoch selection check (``convergence["stop_selection"]``) as one sentence, or ''."""
    if not sel:
        return ""
    return (f" Over the {sel['n']:,} seeds that converged before the last epoch, the final model's replays "
            f"minus its convergence epoch: bumps {signed_interval(sel['bumps'])}, reach "
            f"{signed_interval(sel['reached'], 100, 1)} pp (`stop_selection`).")


def sets_text(sets: Mapping[str, Mapping] | None, most: int = 4) -> str:
    """The most common related sets of a ``structure_sets``-like mapping (name -> Wilson rate), most first."""
    ranked = sorted((sets or {}).items(), key=lambda kv: (-kv[1]["k"], kv[0]))
    return ", ".join(f"{{{k.replace('+', ', ')}}} {rate_text(v, counts=False)}" if k != "none" else
                     f"none {rate_text(v, counts=False)}" for k, v in ranked[:most]) or "–"


# ----------------------------------------------------------------------------------------------
# README: what the default run shows


def default_run_section(summary: Mapping, run_command: str, generator: str, record: str) -> str:
    """README's "What the default run shows" from one run's ``summary.json``.

    Args:
      summary: the run's summary (``claims``, ``claims_first``, ``convergence``, ``learning_curve``,
        ``detection_rate_epoch0``, ``related_sets_epoch0``, ``structure_sets``, ``control_no_fence``).
      run_command: the ``acslwl-run`` command that produced the run.
      generator: the command that writes this section (printed in it).
      record: where the summary is committed (the file the section's test regenerates it from).

    Returns:
      markdown: the 8 final and the 8 first verdicts side by side, the convergence, the learning
      curve, ``improved_share`` and the detection and related sets, each number read from ``summary``.
    """
    final, first = by_id(summary.get("claims")), by_id(summary.get("claims_first"))
    last = by_id(summary.get("claims_last")) if summary.get("claims_last") else None
    rows = []
    for cid, name in claims_lib.NAMES.items():
        row = {"claim": f"({cid}) {name}",
               "final model": f"**{final[cid]['verdict']}**" if cid in final else "–",
               "statistic [95 %] (n), final": claim_stat(final.get(cid)),
               "first HV epoch": f"**{first[cid]['verdict']}**" if cid in first else "–",
               "statistic [95 %] (n), first": claim_stat(first.get(cid))}
        if last is not None:
            row["last epoch"] = f"**{last[cid]['verdict']}**" if cid in last else "–"
            row["statistic [95 %] (n), last"] = claim_stat(last.get(cid))
        rows.append(row)
    conv = summary.get("convergence") or {}
    curve = summary.get("learning_curve") or {}
    improved = curve.get("improved_share")
    control = (summary.get("control_no_fence") or {}).get("detection_rate")
    n_final, n_first = len(held(summary.get("claims"))), len(held(summary.get("claims_first")))
    out = [
        f"One run of {summary['n_seeds']:,} seeds, SPEC defaults otherwise; this section is written from its",
        f"`summary.json` (recorded in `{record}`) by the second command, which runs the first unless",
        "its run is finished (tests/test_report.py regenerates the section from the record and compares it",
        "with this file: do not edit it by hand):",
        "",
        "```bash",
        run_command,
        generator,
        "```",
        "",
        "The claims of SPEC §7 as the run scores them (acslwl_jax/output/claims.py): on the **final",
        "model** (`summary.json[\"claims\"]`: *after* is each seed's convergence epoch, or its last epoch",
        "when it never converged) and, apart, at the first epoch played with the hidden variable",
        "(`summary.json[\"claims_first\"]`, a transient model the loop goes on to replace)"
        + (" and at every seed's last epoch (`summary.json[\"claims_last\"]`: a converged seed's final model"
           " replayed on fresh keys, not picked by the stop rule)" if last is not None else "") + ". Statistic with",
        f"its 95 % interval and the seeds behind it. Final model: {n_final} of {len(claims_lib.NAMES)} hold; "
        f"first HV epoch: {n_first} of {len(claims_lib.NAMES)}"
        + (f"; last epoch: {len(held(summary.get('claims_last')))} of {len(claims_lib.NAMES)}." if last is not None
           else "."),
        "",
        md_table(pd.DataFrame(rows)),
        "",
        f"- Converged (`summary[\"convergence\"]`, `experiment.stop`): {rate_text(conv.get('converged_share'))} "
        f"of the seeds; median epochs played while learning {num(conv.get('median_epochs'))} of "
        f"{conv.get('max_epochs', '–')}."
        + _selection_text(conv.get("stop_selection")),
        "- Improved (`improved_share`: bumps below epoch 0's in each of epochs "
        + (", ".join(map(str, improved["window"])) if improved else "–")
        + f"): {rate_text(improved)} of the seeds.",
        f"- Detection in epoch 0: {rate_text(summary.get('detection_rate_epoch0'))}; the no-fence control "
        f"detects in {rate_text(control)}.",
        f"- Related sets in epoch 0: {sets_text(summary.get('related_sets_epoch0'))}; final structures: "
        f"{sets_text(summary.get('structure_sets'))}.",
        "",
        "The learning curve (`summary[\"learning_curve\"]`; every epoch averages over all seeds, a converged",
        "seed playing its final model):",
        "",
        md_table(learning_curve_table(curve)),
    ]
    return "\n".join(out) + "\n"
