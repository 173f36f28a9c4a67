"""Score ``[ssm]`` settings of the ASL Trunk example on its training runs alone.

Three folds: each holds out one of the runs the config trains on (``beta_1`` … ``beta_3``;
the config's own held-out run, ``beta_4``, stays out of every fold), fits the ``ssm`` stage's
model (:func:`softrom.stages.ssm.fit_log`) and the ARX baseline of the same delays
(``softrom predict``'s: least squares on the tip's delays, the input and a constant, on the
same training episodes) on the rest, and scores both on the held-out run as ``predict``
does (:func:`softrom.core.windows.windowed_rmse`: consecutive windows of 0.1, 0.5, 1 s and
the whole run, each started from the measured history and driven by the recorded inputs),
at ten alignments of the windows (their first start 0 … 9 samples after the history of
``predict``'s table), since a 0.1 s figure moves by tenths of a millimetre with them. The
figure of a fold and horizon is the SSM's RMSE over the baseline's, each averaged over the
alignments; a setting is chosen by the worst of them over every fold and horizon.

Usage::

    python examples/asl_trunk/convert.py RAW_DIR OUT_DIR
    python examples/asl_trunk/folds.py OUT_DIR [KEY=VALUE ...] [--alignments N] [--json]

``KEY=VALUE`` overrides a key of the config's ``[ssm]`` table (a TOML value:
``delays=1 dim=6 cut_end=0.45``). A bad folder, key or value is exit 2 naming it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import sys
import tomllib
import warnings
from pathlib import Path
from typing import Any

import numpy as np

HORIZONS_S: tuple[float | str, ...] = (0.1, 0.5, 1.0, "all")

#: Alignments of the windows each fold is scored at.
ALIGNMENTS = 10


class FoldError(ValueError):
    """A folder, key or value the folds cannot be scored with (exit 2)."""


def _overrides(items: list[str], table: dict[str, Any]) -> dict[str, Any]:
    """``KEY=VALUE`` arguments as ``[ssm]`` keys, each a declared key of ``table``."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise FoldError(f"{item!r}: expected KEY=VALUE (a key of [ssm])")
        if key not in table:
            raise FoldError(f"{key}: not a key of [ssm] (keys: {', '.join(sorted(table))})")
        try:
            out[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError as exc:
            raise FoldError(f"{key}: {value!r} is not a TOML value ({exc})") from None
    return out


def score_folds(out_dir: Path, overrides: dict[str, Any] | None = None,
                alignments: int = ALIGNMENTS) -> dict[str, Any]:
    """The fold table of the example in ``out_dir`` with ``overrides`` of its ``[ssm]``.

    Parameters
    ----------
    out_dir : Path
        A folder ``convert.py`` wrote (its ``softrom.toml`` and episodes).
    overrides : dict, optional
        ``[ssm]`` keys to set (validated as the config loader validates them).
    alignments : int
        Alignments of the windows (>= 1).

    Returns
    -------
    dict
        ``{"ssm": table, "folds": {run: {label: ratio}}, "mean": {label: ratio},
        "worst": ratio, "rmse_mm": {run: {"ssmr": {label: mm}, "arx": {label: mm}}},
        "alignments": n, "first_start": k}``: ratios of the SSM's tip RMSE to the ARX
        baseline's, the RMSEs averaged over the alignments.

    Raises
    ------
    FoldError
        A folder without a config, a bad override, a fit that fails.
    """
    from softrom.core.prediction import ARX, SSMPredictor
    from softrom.core.windows import horizon_label, windowed_rmse
    from softrom.pipeline.config import ConfigError, load_config
    from softrom.stages.log import read_log
    from softrom.stages.prediction import prediction_episode
    from softrom.stages.ssm import fit_log

    config = Path(out_dir) / "softrom.toml"
    if not config.is_file():
        raise FoldError(f"{out_dir}: no softrom.toml (convert the recordings into it first)")
    if alignments < 1:
        raise FoldError(f"--alignments: must be >= 1, got {alignments}")
    text = config.read_text()
    base = load_config(config)
    values = _overrides([f"{k}={json.dumps(v)}" for k, v in (overrides or {}).items()],
                        base.tables["ssm"])
    if values:
        # Through the loader, beside the episodes, so every override is checked as a config
        # key is and the globs resolve as the config's do.
        scratch = config.with_name(".folds.toml")
        scratch.write_text(_with_ssm(text, values))
        try:
            base = load_config(scratch)
        except ConfigError as exc:
            raise FoldError(str(exc).replace(scratch.name, config.name)) from None
        finally:
            scratch.unlink()
    table = base.tables["ssm"]
    log = read_log(base.tables["log"], base.base_dir)
    # predict's windows start after the longest history of the config's table: Koopman's
    # one step of koopman.dt, the arx stage's delays, the SSM's.
    first = max(table["delays"], base.tables["arx"]["delays"],
                int(round(base.tables["koopman"]["dt"] / log.dt)))
    runs = [e for e in log.runs if not log.held(e)]
    if len(runs) < 2:
        raise FoldError(f"{config}: {len(runs)} training run(s); the folds need two or more")
    folds, rmse = {}, {}
    for run in runs:
        fold = dataclasses.replace(log, held_out=log.held_out | {run.name.split("[")[0]})
        try:
            model = SSMPredictor(fit_log(fold, table), origin=fold.equilibrium)
            arx = ARX.fit([prediction_episode(fold, e) for e in fold.training],
                          table["delays"])
        except ValueError as exc:
            raise FoldError(f"fold holding out {run.name}: {exc}") from None
        held = [prediction_episode(fold, run)]
        scores = {}
        for name, predictor in (("ssmr", model), ("arx", arx)):
            tables = [windowed_rmse(predictor.predict, held, HORIZONS_S, log.dt, first + a)
                      for a in range(alignments)]
            scores[name] = {k: float(np.mean([t[k] for t in tables])) for k in tables[0]}
        rmse[run.name] = scores
        folds[run.name] = {k: scores["ssmr"][k] / scores["arx"][k] for k in scores["ssmr"]}
    labels = [horizon_label(h) for h in HORIZONS_S]
    mean = {k: float(np.mean([f[k] for f in folds.values()])) for k in labels}
    worst = max(max(f.values()) for f in folds.values())
    return {"ssm": {k: table[k] for k in sorted(table)}, "folds": folds, "mean": mean,
            "worst": worst if math.isfinite(worst) else math.inf, "rmse_mm": rmse,
            "alignments": alignments, "first_start": first}


def _with_ssm(text: str, values: dict[str, Any]) -> str:
    """The config ``text`` with the ``[ssm]`` keys of ``values`` set (their own lines
    replaced, or added at the table's top)."""
    head, sep, rest = text.partition("[ssm]\n")
    if not sep:
        raise FoldError("the example's softrom.toml has no [ssm] table")
    body, nxt, tail = rest.partition("\n[")
    for key, value in values.items():
        # An optional key set to None is left unset (TOML has no null).
        line = "" if value is None else f"{key} = {json.dumps(value)}"
        body, n = re.subn(rf"(?m)^{key}\s*=.*$", lambda _, line=line: line, body)
        if not n:
            body = f"{line}\n{body}"
    return head + sep + body + nxt + tail


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out_dir", type=Path, help="a folder convert.py wrote")
    parser.add_argument("set", nargs="*", metavar="KEY=VALUE", help="[ssm] keys to set")
    parser.add_argument("--alignments", type=int, default=ALIGNMENTS)
    parser.add_argument("--json", action="store_true", help="print the table as JSON")
    args = parser.parse_args(argv)
    # A dropped decay is one line, as the CLI prints it.
    warnings.showwarning = lambda message, *_: print(f"warning: {message}", file=sys.stderr)
    try:
        config = args.out_dir / "softrom.toml"
        if not config.is_file():
            raise FoldError(f"{args.out_dir}: no softrom.toml (convert the recordings into "
                            f"it first)")
        from softrom.pipeline.config import load_config
        table = load_config(config).tables["ssm"]
        report = score_folds(args.out_dir, _overrides(args.set, table), args.alignments)
    except FoldError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    labels = list(report["mean"])
    print(f"SSM tip RMSE / ARX baseline's ({report['alignments']} alignments, windows from "
          f"sample {report['first_start']})")
    print(f"{'held out':<24}" + "".join(f"{h + (' s' if h != 'all' else ''):>9}"
                                        for h in labels))
    for name, row in report["folds"].items():
        print(f"{name:<24}" + "".join(f"{row[h]:9.3f}" for h in labels))
    print(f"{'mean':<24}" + "".join(f"{report['mean'][h]:9.3f}" for h in labels))
    print(f"worst over every fold and horizon: {report['worst']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
