"""The bench's one table: rows from the section results, as plain text and as Markdown.

A row is ``{"section", "case", "metric", "value", "note"}``; ``value`` is a number or None
(a measurement that failed or is missing, with the reason in ``note``).
"""
from __future__ import annotations

import math
from typing import Any, Iterable

COLUMNS = ("section", "case", "metric", "value", "note")
SEQUENCE_ORDER = ("kitti_07", "synthetic_day", "synthetic_night")
FRONTEND_ORDER = ("defeat", "orb", "sift", "posenet")


def row(section: str, case: str, metric: str, value: Any, note: str = "") -> dict:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    return {"section": section, "case": case, "metric": metric, "value": float(value) if ok else None,
            "note": note}


def _err(d: Any) -> str:
    """A short note for a failed cell (``{"error": ...}``), else ''."""
    if isinstance(d, dict) and "error" in d:
        return "failed: " + str(d["error"]).split("\n")[0][:160]
    return ""


def speed_rows(s: dict) -> list[dict]:
    if _err(s):
        return [row("speed", "DeFeat networks", "frames/s", None, _err(s))]
    size = "x".join(str(v) for v in s.get("nets_size") or [])
    points = s.get("profile", {}).get("forward", {}).get("points", "?")
    out = [row("speed", f"bare DeFeat forward (Disp+Feat+Pose) {size}, dense maps", "frames/s", s.get("dense_nets_fps")),
           row("speed", f"bare DeFeat forward {size}, FeatNet at {points} points a frame (as slam.run)", "frames/s",
               s.get("nets_fps"))]
    for name, v in s.get("slam_defeat", {}).items():
        out.append(row("speed", f"SLAM end to end, defeat, {name}", "frames/s", v["fps"]))
        ratio = s.get("slam_over_nets", {}).get(name)
        size = "x".join(str(x) for x in v.get("working_size") or s.get("nets_size") or [])
        out.append(row("speed", f"SLAM / bare forward at {size}, {name}", "ratio", ratio,
                       "" if ratio is not None else "no bare timing at this working size"))
    for name, v in s.get("recording_over_run", {}).items():
        out.append(row("speed", f"rerun recording / run time, defeat, {name}", "ratio", v, "slam.run --rerun; target <= 0.10"))
    p = s.get("profile", {})
    tb = p.get("train_batch", "?")
    out += [row("speed", f"training step (batch {tb})", "s", s.get("train_step_s")),
            row("speed", f"bare forward+backward of the 3 nets (batch {tb})", "s", s.get("bare_fwd_bwd_s")),
            row("speed", "training step / bare forward+backward", "ratio", s.get("train_over_bare"))]
    return out


def long_rows(s: dict) -> list[dict]:
    if _err(s):
        return [row("long drive", "per-frame cost", "s", None, _err(s))]
    case = f"{s.get('frames')} synthetic frames {'x'.join(map(str, s.get('size', [])))}, {s.get('frontend')}"
    out = [row("long drive", case, "frames/s", s.get("fps"))]
    if "missing" in s:
        return out + [row("long drive", case, f"per-frame s at frame {p}", None, s["missing"])
                      for p in s.get("probes", [])]
    for p, v in s.get("cost_s", {}).items():
        out.append(row("long drive", case, f"per-frame s at frame {p}", v))
    out.append(row("long drive", case, "late / early per-frame cost", s.get("growth"), "must stay ~1"))
    return out


def accuracy_rows(s: dict) -> list[dict]:
    if _err(s):
        return [row("accuracy", "all", "ATE Sim3 [m]", None, _err(s))]
    out = []
    seqs = [n for n in SEQUENCE_ORDER if n in s] + [n for n in s if n not in SEQUENCE_ORDER]
    for name in seqs:
        per = s[name]
        fes = [f for f in FRONTEND_ORDER if f in per] + [f for f in per if f not in FRONTEND_ORDER]
        for fe in fes:
            m = per[fe]
            fps = f", {m['fps']:.2f} fps" if m.get("fps") else ""
            note = _err(m) or (f"{m.get('frames')} frames{fps}" if m.get("frames") else "")
            if m.get("config") and not _err(m):
                note = f"{note}, {m['config']}" if note else m["config"]
            case = f"{name}, {fe}"
            out += [row("accuracy", case, "ATE Sim3 [m]", m.get("ate_sim3"), note),
                    row("accuracy", case, "RPE trans [m]", m.get("rpe_trans")),
                    row("accuracy", case, "RPE rot [deg]", m.get("rpe_rot_deg"))]
    return out


def ablation_rows(s: dict) -> list[dict]:
    if _err(s):
        return [row("ablation", "full vs no feat", "abs_rel", None, _err(s))]
    out = []
    for model, per in s.get("depth", {}).items():
        for cond, m in per.items():
            note = _err(m) or (f"{m.get('n_images')} images, median scaling, no crop" if "n_images" in m else "")
            out += [row("ablation", f"{model} model, depth, {cond}", "abs_rel", m.get("abs_rel"), note),
                    row("ablation", f"{model} model, depth, {cond}", "a1", m.get("a1"))]
    for model, m in s.get("ate_night", {}).items():
        out.append(row("ablation", f"{model} model, SLAM night (orb + learned depth)", "ATE Sim3 [m]",
                       m.get("ate_sim3"), _err(m)))
    return out


def feature_rows(s: dict) -> list[dict]:
    """SAND AUC rows, then FeatNet's diagnostics and the RobotCar day/night pair check (when run)."""
    out = sand_rows(s)
    if "diagnostics" in s:
        out += diagnostic_rows(s["diagnostics"])
    if "day_night_pairs" in s:
        out += pair_rows(s["day_night_pairs"])
    return out


def sand_rows(s: dict) -> list[dict]:
    if _err(s):
        return [row("features", "SAND", "AUC global", None, _err(s))]
    out = []
    n_frame = s.get("protocol", {}).get("frame_candidates", "?")
    for kind in ("day-day", "day-night"):
        per = s.get(kind)
        if per is None:
            out.append(row("features", kind, "AUC global", None, "no usable pairs"))
            continue
        for m in ("featnet", "position", "orb", "sift"):
            if m not in per:
                continue
            rec = per[m]
            note = f"{per['pairs']} pairs, {rec['points']} points"
            if m == "position":
                note += "; reference: the descriptor is the pixel (u, v) itself"
            out += [row("features", f"{kind}, {m}", "AUC global", rec.get("auc_global"), note),
                    row("features", f"{kind}, {m}", "AUC local", rec.get("auc_local")),
                    row("features", f"{kind}, {m}", f"top-1 of a frame's {n_frame} points", rec.get("top1_frame"))]
    return out


def diagnostic_rows(s: dict) -> list[dict]:
    """Per condition: positional share and true-match rate; by day also the L_F argmin scale."""
    out = []
    for cond in ("day", "night"):
        d, case = s.get(cond), f"synthetic_{cond}, featnet"
        if d is None:
            continue
        if _err(d):
            out.append(row("features", case, "positional share of descriptor variance", None, _err(d)))
            continue
        size = "x".join(str(v) for v in d.get("size") or [])
        out += [row("features", case, "positional share of descriptor variance", d.get("positional_share"),
                    f"{len(d.get('frames') or [])} frames at {size}; ~1: a code of pixel position"),
                row("features", case, "descriptor spread", d.get("descriptor_spread"),
                    "half the mean squared distance of two random descriptors; ~0: one narrow cone"),
                row("features", case, "true match beats same pixel", d.get("true_match_rate"),
                    f"{d.get('true_match_points')} matches t -> t+1, flow > {d.get('min_flow_px')} px; 0: positional")]
        if cond == "day":
            out.append(row("features", case, "L_F argmin translation scale", d.get("feat_warp_argmin_scale"),
                           f"ground-truth pose, translation x s; 1: the true motion, 0: positional; "
                           f"L_P (RGB control) argmin {d.get('photo_warp_argmin_scale')}"))
    return out


PAIR_LABELS = {"defeat": "featnet"}


def pair_rows(s: dict) -> list[dict]:
    """Per front end and RobotCar pair: F-matrix inliers same place / other place and their ratio."""
    out = []
    for fe, rec in s.items():
        name = PAIR_LABELS.get(fe, fe)
        if _err(rec):
            out.append(row("features", f"RobotCar day/night pairs, {name}", "F inliers, same place", None, _err(rec)))
            continue
        size = "x".join(str(v) for v in rec.get("working_size") or [])
        for p in rec.get("pairs", []):
            case = f"RobotCar day/night pair {p['pair']}, {name}"
            same, other = p["same_place"], p["other_place"]
            out += [row("features", case, "F inliers, same place", same["inliers"],
                        f"{same['matches']} matches at {size}"),
                    row("features", case, "F inliers, other place", other["inliers"], f"{other['matches']} matches"),
                    row("features", case, "same / other place inliers", p["inlier_ratio"],
                        "random matches fit an F too: > 1 needed")]
    return out


def multisession_rows(s: dict) -> list[dict]:
    if _err(s):
        return [row("multisession", "night vs night + day", "ATE Sim3 [m]", None, _err(s))]
    out = []
    runs = (("day", "synthetic_day"), ("night", "synthetic_night alone"), ("night_with_day", "synthetic_night + day"))
    for seed, per in s.get("seeds", {}).items():
        for key, case in runs:
            m = per.get(key, {})
            note = _err(m) or (f"{m.get('loop_closures')} loop / {m.get('cross_session_closures')} "
                               "cross-session closures")
            out.append(row("multisession", f"{case}, seed {seed}", "ATE Sim3 [m]", m.get("ate_sim3"), note))
    pairs = [(p["night"].get("ate_sim3"), p["night_with_day"].get("ate_sim3")) for p in s.get("seeds", {}).values()
             if not _err(p.get("night", {})) and not _err(p.get("night_with_day", {}))]
    pairs = [(a, b) for a, b in pairs if a is not None and b is not None]
    if pairs:
        ratio = sum(b for _, b in pairs) / sum(a for a, _ in pairs)
        out.append(row("multisession", "synthetic_night, mean over seeds", "ATE with / without the day run",
                       ratio, f"{len(pairs)} seeds; < 1: the reference helps"))
    return out


ROW_MAKERS = {"speed": speed_rows, "long": long_rows, "accuracy": accuracy_rows, "ablation": ablation_rows,
              "features": feature_rows, "multisession": multisession_rows}


def build_rows(sections: dict) -> list[dict]:
    """Table rows of every section present, in the bench's fixed order."""
    out = []
    for name, make in ROW_MAKERS.items():
        if name in sections:
            out += make(sections[name])
    return out


def format_value(v: float | None) -> str:
    """Three significant figures for small numbers, no scientific notation for ordinary ones."""
    if v is None:
        return "—"
    a = abs(v)
    if a == 0:
        return "0"
    if a >= 1000:
        return f"{v:.0f}"
    if a >= 0.01:
        return f"{v:.3g}" if a < 100 else f"{v:.1f}"
    return f"{v:.2e}"


def _cells(rows: Iterable[dict]) -> list[list[str]]:
    return [[r["section"], r["case"], r["metric"], format_value(r["value"]), r["note"]] for r in rows]


def format_table(rows: list[dict]) -> str:
    """Fixed-width text table with a header line."""
    body = _cells(rows)
    head = [c.capitalize() for c in COLUMNS]
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    return "\n".join([line(head), line(["-" * w for w in widths]), *map(line, body)])


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def format_markdown(rows: list[dict], meta: dict | None = None) -> str:
    """A Markdown table (numbers right-aligned), preceded by one provenance line when ``meta`` is given."""
    out = []
    if meta:
        out.append(provenance_line(meta) + "\n")
        out.append(config_line(meta) + "\n")
    out.append("| " + " | ".join(c.capitalize() for c in COLUMNS) + " |")
    out.append("|---|---|---|--:|---|")
    for cells in _cells(rows):
        out.append("| " + " | ".join(_md_escape(c) for c in cells) + " |")
    return "\n".join(out) + "\n"


def provenance_line(meta: dict) -> str:
    git = meta.get("git") or {}
    commit = (git.get("commit") or "unknown")[:12] + (" (modified)" if git.get("dirty") else "")
    m = meta.get("machine", {})
    mode = "quick" if meta.get("config", {}).get("quick") else "full"
    secs = meta.get("seconds")
    took = f", {secs / 60:.1f} min" if isinstance(secs, (int, float)) else ""
    return (f"DeFeat-SLAM bench ({mode}{took}), version {meta.get('version')}, commit {commit}, "
            f"{m.get('cpu_count')} CPUs, {m.get('platform')}, {meta.get('date')}")


def config_line(meta: dict) -> str:
    """The run's sizes and checkpoints in one line (the full config is in bench.json)."""
    c = meta.get("config", {})
    name = lambda p: str(p).replace("\\", "/").rsplit("/", 1)[-1]  # noqa: E731
    size = "x".join(str(v) for v in c.get("synth_size", []))
    kitti = c.get("kitti_frames") or "all"
    return (f"Config: synthetic day/night {c.get('synth_frames')} frames at {size}, kitti_07 {kitti} frames, "
            f"long drive {c.get('long_frames')} frames, {c.get('feature_pairs')} feature pairs per kind; "
            f"checkpoints {name(c.get('checkpoint'))} / {name(c.get('checkpoint_nofeat'))}")
