"""Which constraint binds per speed band, from a tuning result's per-cell bounds (README block ``tuning_bounds``).

:func:`speed_rows` aggregates the cells of one driver and speed over the tracks; :func:`bands`
groups consecutive speeds by what bounds ``P_m`` there: ``"cap"`` where the rig's cap keeps the
ceiling (:func:`services.tuning.bounds.pm_ceiling`) below the goal's ``P_m_min`` in every cell,
``"design"`` where the ceiling is above it in every cell (the cap does not bind; the design's
trade-off with the lane does), ``"mixed"`` otherwise. :func:`bounds_markdown` writes both, every
figure from the result JSON.
"""

from __future__ import annotations

from collections import Counter
from typing import Any, Mapping

__all__ = ["speed_rows", "bands", "bounds_markdown"]


def _zero(x: float) -> float:
    return 0.0 if abs(x) < 1e-9 else float(x)


def _span(vals, fmt: str = ".2f") -> str:
    lo, hi = format(min(vals), fmt), format(max(vals), fmt)
    return lo if lo == hi else f"{lo}-{hi}"


def speed_rows(result: Mapping[str, Any], law: str = "tuned") -> list[dict]:
    """One row per driver and speed of a result's cells (refreshed: with ``bounds``), over its tracks.

    Parameters
    ----------
    result : mapping
        A tuning result (``ecopilot tune``, or ``--report R --refresh``) whose cells carry ``bounds``.
    law : str, default "tuned"
        The law whose achieved ``P_m`` and binding constraints are reported.

    Returns
    -------
    list of dict
        ``driver``, ``speed`` [m/s], ``tracks``, ``ceiling`` (per track, smallest over seeds; None =
        inf), ``cap_binds`` (cells), ``steady_ycg_per_Nm`` [m/(N m)], ``P_m`` (the law's, per track),
        ``binding`` (constraint -> cells), ``met`` (cells meeting the goal), ``node`` (the search
        node's ``bounds`` at a searched speed, else None).

    Raises
    ------
    KeyError
        A cell without ``bounds`` (a result written before them: refresh it).
    """
    rows: dict[tuple, dict] = {}
    nodes = result.get("nodes") or {}
    for c in result["cells"]:
        b = c["bounds"]
        key = (c["driver"], float(c["speed"]))
        r = rows.setdefault(key, {"driver": c["driver"], "speed": float(c["speed"]), "tracks": [], "ceiling": [],
                                  "cap_binds": 0, "steady_ycg_per_Nm": _zero(b["steady_ycg_per_Nm"]), "P_m": [],
                                  "binding": Counter(), "met": 0,
                                  "node": (nodes.get(f"{c['driver']}@{c['speed']:g}") or {}).get("bounds")})
        x = c["laws"][law]
        r["tracks"].append(c["track"])
        r["ceiling"].append(b["P_m_ceiling"])
        r["cap_binds"] += int(bool(b["cap_binds"]))
        r["P_m"].append(x["P_m"])
        r["binding"].update(x["binding"])
        r["met"] += int(bool(x["meets_goal"]))
    out = sorted(rows.values(), key=lambda r: (list(dict.fromkeys(c["driver"] for c in result["cells"])).index(r["driver"]),
                                              r["speed"]))
    for r in out:
        r["binding"] = dict(r["binding"].most_common())
    return out


def bands(rows: list[dict]) -> list[dict]:
    """Consecutive speeds of one driver grouped by what bounds ``P_m`` (see the module doc).

    Parameters
    ----------
    rows : list of dict
        :func:`speed_rows`.

    Returns
    -------
    list of dict
        ``driver``, ``kind`` (``"cap"``, ``"design"``, ``"mixed"``), ``speeds`` [m/s] and ``rows``.
    """
    out: list[dict] = []
    for r in rows:
        n = len(r["tracks"])
        kind = "cap" if r["cap_binds"] == n else ("design" if r["cap_binds"] == 0 else "mixed")
        if out and out[-1]["driver"] == r["driver"] and out[-1]["kind"] == kind:
            out[-1]["speeds"].append(r["speed"])
            out[-1]["rows"].append(r)
        else:
            out.append({"driver": r["driver"], "kind": kind, "speeds": [r["speed"]], "rows": [r]})
    return out


def _ceil_text(vals) -> str:
    fin = [v for v in vals if v is not None]
    return (_span(fin) if fin else "") + (" (inf in some)" if len(fin) < len(vals) else "")


def bounds_markdown(result: Mapping[str, Any], law: str = "tuned") -> str:
    """The README block: a table per driver and speed, then one line per speed band saying what binds.

    Parameters
    ----------
    result : mapping
        A refreshed tuning result (cells with ``bounds``).
    law : str, default "tuned"
        The law reported.

    Returns
    -------
    str
        Markdown.
    """
    g = result["spec"]["goal"]
    m = result["spec"]["matrix"]
    rows = speed_rows(result, law)
    head = ["driver", "v m/s", f"P_m ceiling at {m['torque_cap']:g} N m (tracks)", "cap binds (cells)",
            "steady y_CG per N m [m]", f"`{law}` P_m", f"`{law}` binds (cells)",
            "search node: best P_m keeping the lane / best worst-mean ratio with P_m >= "
            f"{g['P_m_min']:g} (trials)"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * 4 + "---|---|---|"]
    for r in rows:
        nd = r["node"]
        node = ""
        if nd:
            a = f"{nd['P_m_best_lane_ok']:.3f}" if nd["P_m_best_lane_ok"] is not None else "none keeps it"
            b = f"{nd['mean_ratio_best_P_m_ok']:.3f}" if nd["mean_ratio_best_P_m_ok"] is not None else \
                f"none reaches it (max {nd['P_m_max']:.3f})"
            node = f"{a} ({nd['lane_ok']}/{nd['trials']}) / {b} ({nd['P_m_ok']}/{nd['trials']})"
        lines.append("| " + " | ".join([
            r["driver"], f"{r['speed']:g}", _ceil_text(r["ceiling"]), f"{r['cap_binds']}/{len(r['tracks'])}",
            f"{r['steady_ycg_per_Nm']:.3f}", _span(r["P_m"], ".3f"),
            ", ".join(f"{k} {n}" for k, n in r["binding"].items()) or "none", node]) + " |")
    text = "\n".join(lines) + "\n"
    notes = []
    for bd in bands(rows):
        sp = bd["speeds"]
        where = f"{bd['driver']} driver, {_span(sp, 'g')} m/s"
        ceil = [v for r in bd["rows"] for v in r["ceiling"] if v is not None]
        pm = [v for r in bd["rows"] for v in r["P_m"]]
        cells = sum(len(r["tracks"]) for r in bd["rows"])
        low = sum(r["binding"].get("P_m_low", 0) for r in bd["rows"])
        if bd["kind"] == "cap":
            notes.append(f"- {where}: **the cap binds**. P_m ceiling at the cap {_span(ceil, '.3f')} < P_m_min "
                         f"{g['P_m_min']:g} in all {cells} cells: with the column torque the driver alone applies, "
                         f"no design meets the goal there at {m['torque_cap']:g} N m; `{law}` reaches P_m {_span(pm, '.3f')} "
                         f"({_span([p / c for r in bd['rows'] for p, c in zip(r['P_m'], r['ceiling']) if c], '.2f')} "
                         "of the ceiling).")
            continue
        gains = [r["steady_ycg_per_Nm"] for r in bd["rows"]]
        nodes = [(r["speed"], r["node"]) for r in bd["rows"] if r["node"]]
        why = (f"steady y_CG {_span(gains, '.2f')} m per N m of steady assistance: every N m of steady share "
               "the assistance takes in a bend moves the car that far off the lane centre, so P_m_min and "
               "mean <= alone pull against each other" if max(gains) > 1e-6 else
               "steady y_CG 0 m per N m (the driver's integrator removes the steady offset), so the conflict "
               "is not the steady one; the search's trials show it all the same")
        front = "; ".join(
            f"at {v:g} m/s " + (f"the best P_m of the {nd['lane_ok']} of {nd['trials']} trials keeping the lane "
                                f"is {nd['P_m_best_lane_ok']:.3f}" if nd["P_m_best_lane_ok"] is not None
                                else f"none of {nd['trials']} trials keeps the lane")
            + ", " + (f"the {nd['P_m_ok']} trials with P_m >= {g['P_m_min']:g} have worst mean ratio >= "
                      f"{nd['mean_ratio_best_P_m_ok']:.3f}" if nd["mean_ratio_best_P_m_ok"] is not None
                      else f"no trial reaches P_m {g['P_m_min']:g} (max {nd['P_m_max']:.3f})")
            for v, nd in nodes)
        lead = "**the cap does not bind**" if bd["kind"] == "design" else "**the cap binds in some cells**"
        notes.append(f"- {where}: {lead} (P_m ceiling {_ceil_text([v for r in bd['rows'] for v in r['ceiling']])}); "
                     f"P_m_low binds in {low}/{cells} cells with `{law}` P_m {_span(pm, '.3f')}: the lane does "
                     f"({why})" + (f"; {front}." if front else "."))
    return text + "\n" + "\n".join(notes) + "\n"
