"""BENCHMARKS.md from the JSON results in bench/results/ (compare.json plus the other benchmarks when present).

    .venv/bin/python bench/report.py        # re-render without re-running anything

The comparison and diagnosis tables are laid out here; the other benchmarks' JSONs (core, train, node,
synthetic) are rendered generically (lists of records -> tables, scalars -> key/value rows) so a new field
shows up without touching this file.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
sys.path.insert(0, str(BENCH))
from freshness import mark  # noqa: E402
OTHER_RESULTS = (  # (file, heading, what it measures, the command that makes it)
    ("core.json", "Core step timing and FLOP efficiency", "bench/bench_core.py"),
    ("train.json", "Training throughput", "bench/bench_train.py"),
    ("node.json", "Node latency", "bench/bench_node.py"),
    ("synthetic.json", "Synthetic data generator", "bench/bench_synthetic.py"),
)


def fmt(v: Any, digits: int = 4) -> str:
    """A table cell: floats to `digits` significant figures, None as an em dash."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v == 0:
            return "0"
        if abs(v) >= 10 ** digits:
            return f"{v:.0f}"
        return f"{v:.{digits}g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(fmt(x, digits) for x in v) if len(v) <= 6 else f"[{len(v)} values]"
    if isinstance(v, dict):
        return ", ".join(f"{k}={fmt(x, digits)}" for k, x in v.items())
    return str(v).replace("|", "\\|").replace("\n", " ")


def table(header: list[str], rows: list[list[Any]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(c if isinstance(c, str) else fmt(c) for c in r) + " |" for r in rows]
    return out


def _pm(v: float | None, digits: int = 2) -> str:
    return "—" if v is None else f"{v:+.{digits}f}"


# ---------------------------------------------------------------------------------------------- compare


def compare_section(doc: dict[str, Any]) -> list[str]:
    meta = doc.get("meta", {})
    lines = ["## selfcal vs COLMAP: the same frames from the same wrong nominal K", "",
             mark("bench/results/compare.json", doc), "",
             f"Nominal K = truth with each of fx, fy, cx, cy off by {100 * meta.get('nominal_error', 0.1):.0f} % "
             "(seeded signs, the bag's /camera/camera_info); errors are the final K minus the truth "
             "(/ground_truth/camera_info) at the bag's resolution: fx, fy in %, cx, cy in px. selfcal = "
             f"`selfcal replay BAG --report R.json {meta.get('replay_args') or ''}`".replace(" `", "`") + "; COLMAP = "
             f"pycolmap {meta.get('pycolmap', '?')} SIFT ({meta.get('max_features', '?')} features) + exhaustive "
             "(≤ 40 frames) or sequential matching + incremental mapping with one shared PINHOLE camera started at "
             "the nominal K, fx/fy/cx/cy refined in bundle adjustment (bench/colmap.py). Wall time and peak RSS "
             f"are of each method's own child process, {meta.get('threads', 2)} threads each. "
             "'calib' = produced a calibration (selfcal: the gate accepted a K that differs from the nominal; COLMAP: "
             "a finite K from a model holding at least half the frames; a smaller fragment's K is shown in "
             "parentheses and not scored). Errors of a selfcal run without a calibration are those of the "
             "nominal it kept publishing.",
             ""]
    rows = []
    for r in doc.get("datasets", []):
        if r.get("skipped"):
            rows.append([r["name"], "—", "skipped", "", "", "", "", "", "", "", "", r["skipped"]])
            continue
        ne = r.get("nominal_error") or {}
        rows.append([r["name"], "nominal", "—", _pm(ne.get("fx_pct")), _pm(ne.get("fy_pct")),
                     _pm(ne.get("cx_px"), 1), _pm(ne.get("cy_px"), 1), "", "", "", "", f"{r['frames']} frames"])
        for name, m in r.get("methods", {}).items():
            e = m.get("error") or {}
            wrap = "{}"
            if not e and m.get("error_unusable"):  # a fragment's K: shown in parentheses, never scored
                e, wrap = m["error_unusable"], "({})"
            if not m.get("ran"):
                rows.append([r["name"], name, "not run", "", "", "", "", "", "", "", "", m.get("reason", "")])
                continue
            note = m.get("reason") or ""
            ce = m.get("candidate_error")
            if name == "selfcal" and ce:  # what it would publish next, had the gate let it through
                note += (("; " if note else "") + f"last candidate fx {ce['fx_pct']:+.2f} %, fy {ce['fy_pct']:+.2f} %, "
                         f"cx {ce['cx_px']:+.1f}, cy {ce['cy_px']:+.1f} px")
            if name == "colmap":
                extra = f"{m.get('registered', 0)}/{m.get('images', '?')} reg, {m.get('models', 0)} models"
            elif m.get("steps") is not None:
                extra = f"{m.get('accepted', 0)}/{m.get('rounds', 0)} acc, {m.get('steps')} steps"
            else:
                extra = "—"
            rows.append([r["name"], name, fmt(bool(m.get("produced_calibration"))),
                         *(wrap.format(v) for v in (_pm(e.get("fx_pct")), _pm(e.get("fy_pct")),
                                                    _pm(e.get("cx_px"), 1), _pm(e.get("cy_px"), 1))),
                         fmt(m.get("reproj_px"), 3), extra, fmt(m.get("wall_s"), 3), fmt(m.get("peak_rss_mb"), 4),
                         note])
    lines += table(["dataset", "method", "calib", "fx %", "fy %", "cx px", "cy px", "reproj px",
                    "registered / accepted", "wall s", "peak RSS MB", "note"], rows)
    summ = doc.get("summary") or {}
    if summ:
        lines += ["", "Medians per method: errors (absolute) over the calibrations it produced, time and memory over "
                  "its completed runs:", ""]
        lines += table(["method", "completed runs", "failed runs", "calibrations", "abs fx %", "abs fy %",
                        "abs cx px", "abs cy px", "wall s", "peak RSS MB"],
                       [[k, v["runs"], v.get("failed", 0), v["calibrations"], v["median_abs_fx_pct"],
                         v["median_abs_fy_pct"],
                         v["median_abs_cx_px"], v["median_abs_cy_px"], v["median_wall_s"], v["median_peak_rss_mb"]]
                        for k, v in summ.items()])
    return lines


def by_motion_section(doc: dict[str, Any]) -> list[str]:
    """Per kind of data (turns / straight / KITTI) and method: calibrations made and median absolute errors."""
    import statistics

    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in doc.get("datasets", []):
        if r.get("skipped"):
            continue
        kind = "KITTI" if r["kind"] == "kitti" else f"synthetic {r['motion']}"
        for name, m in r.get("methods", {}).items():
            if m.get("ran"):
                groups.setdefault((kind, name), []).append(m)
    if not groups:
        return []

    def med(ms: list[dict[str, Any]], key: str) -> float | None:
        vals = [abs(m["error"][key]) for m in ms if m.get("produced_calibration") and m.get("error")]
        return statistics.median(vals) if vals else None

    rows = []
    for (kind, name), ms in groups.items():
        walls = [m["wall_s"] for m in ms if m.get("wall_s") is not None]
        rows.append([kind, name, f"{sum(bool(m.get('produced_calibration')) for m in ms)}/{len(ms)}",
                     med(ms, "fx_pct"), med(ms, "fy_pct"), med(ms, "cx_px"), med(ms, "cy_px"),
                     statistics.median(walls) if walls else None])
    return ["", "By kind of data (median absolute error over the calibrations produced; all resolutions and "
            "seeds together):", ""] + table(["data", "method", "calibrations", "abs fx %", "abs fy %", "abs cx px",
                                             "abs cy px", "median wall s"], rows)


def diagnosis_section(diag: dict[str, Any] | None) -> list[str]:
    if not diag:
        return []
    lines = ["", "## Diagnosis: where the gap comes from, measured", ""]
    for item in diag.get("items", []):
        lines += [f"### {item['title']}", "", item.get("text", ""), ""]
        if item.get("table"):
            lines += table(item["table"]["header"], item["table"]["rows"]) + [""]
    return lines


def notes_section() -> list[str]:
    """What the tables mean, from the development runs (kept here so a regenerated file keeps the reasoning)."""
    path = BENCH / "NOTES.md"
    if not path.is_file():
        return []
    return ["", path.read_text().strip()]


# ---------------------------------------------------------------------------------------------- others


def generic_section(doc: Any, heading: str, source: str, command: str) -> list[str]:
    """Render an unknown results JSON: machine line, then lists of records as tables, nested dicts recursively,
    scalars as metric/value rows, embedded Markdown tables verbatim."""
    lines = [f"## {heading}", "", mark(source, doc), "", f"From `{source}` (made by `{command}`)."]
    if not isinstance(doc, dict):
        return lines + ["", fmt(doc)]
    return lines + _render_dict(doc, depth=0)


def _render_dict(doc: dict[str, Any], depth: int) -> list[str]:
    scalars: list[list[Any]] = []
    blocks: list[str] = []
    for key, val in doc.items():
        if isinstance(val, list) and val and all(isinstance(x, dict) for x in val):
            blocks += ["", f"**{key}**", ""] + records_table(val)
        elif isinstance(val, dict) and val and all(isinstance(x, dict) for x in val.values()):
            blocks += ["", f"**{key}**", ""] + records_table([{"name": k, **v} for k, v in val.items()])
        elif key in ("meta", "machine", "env", "environment") and isinstance(val, dict):
            blocks = ["", "Machine / settings: " + fmt(val)] + blocks
        elif isinstance(val, dict) and depth < 2 and any(isinstance(x, (dict, list)) for x in val.values()):
            blocks += ["", f"**{key}**"] + _render_dict(val, depth + 1)
        elif isinstance(val, str) and "\n|" in val:  # a Markdown table someone already laid out
            blocks += ["", f"**{key}**", "", val.strip()]
        else:
            scalars.append([key, val])
    if scalars:
        blocks += [""] + table(["metric", "value"], scalars)
    return blocks


def records_table(records: list[dict[str, Any]], max_rows: int = 12) -> list[str]:
    cols: list[str] = []
    for r in records:
        cols += [k for k in r if k not in cols]
    shown = records if len(records) <= max_rows else records[:max_rows]
    out = table(cols, [[r.get(c) for c in cols] for r in shown])
    if len(records) > len(shown):
        out.append(f"| … {len(records) - len(shown)} more rows in the JSON |" + " |" * (len(cols) - 1))
    return out


# ---------------------------------------------------------------------------------------------- overview


def _get(doc: Any, *path: Any) -> Any:
    """doc[path[0]][path[1]]..., or None where anything is missing (the other results' schemas may change)."""
    for key in path:
        try:
            doc = doc[key]
        except (KeyError, IndexError, TypeError):
            return None
    return doc


def overview_section(results: Path, doc: dict[str, Any] | None) -> list[str]:
    """The whole picture in one table: accuracy vs COLMAP, step cost, training throughput, node latency."""
    rows: list[list[Any]] = []
    for method, v in ((doc or {}).get("summary") or {}).items():
        acc = (f"median abs error fx {fmt(v['median_abs_fx_pct'], 3)} %, fy {fmt(v['median_abs_fy_pct'], 3)} %, "
               f"cx {fmt(v['median_abs_cx_px'], 3)} px, cy {fmt(v['median_abs_cy_px'], 3)} px"
               if v.get("calibrations") else "no calibration produced")
        failed = f", {v['failed']} failed" if v.get("failed") else ""
        rows.append([f"calibration accuracy: {method}", f"{v['calibrations']}/{v['runs']} runs calibrated{failed}",
                     f"{acc}; median wall {fmt(v['median_wall_s'], 3)} s, peak RSS {fmt(v['median_peak_rss_mb'], 3)} MB",
                     "compare.json"])
    core = _load(results / "core.json")
    for r in _get(core, "steps") or []:
        if r.get("encoder") == "R18" and r.get("resolution") == "96x320":
            rows.append([f"step time: {r.get('step')}", f"R18 96x320, batch {r.get('batch')}",
                         f"{fmt(r.get('median_s'), 3)} s/step, {fmt(r.get('achieved_gflops_per_s'), 3)} GFLOP/s "
                         f"= {fmt(100 * r['efficiency_vs_gemm'], 3) if r.get('efficiency_vs_gemm') else '—'} % of "
                         f"fp32 GEMM ({fmt(_get(core, 'gemm_gflops_per_s', 'start'), 3)} GFLOP/s)", "core.json"])
    train = _load(results / "train.json")
    for r in _get(train, "speed") or []:
        rows.append(["training throughput", f"R{r.get('encoder')} {r.get('height')}x{r.get('width')}, batch "
                     f"{r.get('batch')}", f"{fmt(r.get('images_per_s'), 3)} images/s "
                     f"({fmt(r.get('step_s_median'), 3)} s/step)", "train.json"])
    node = _load(results / "node.json")
    for name, r in (_get(node, "callback", "node") or {}).items():
        if isinstance(r, dict):
            rows.append(["node latency", f"{name} input", f"callback median {fmt(r.get('callback_ms_median'), 3)} ms, "
                         f"p99 {fmt(r.get('callback_ms_p99'), 3)} ms; first round after "
                         f"{fmt(r.get('first_round_s'), 3)} s; {r.get('rounds')} rounds", "node.json"])
    if _get(node, "rss", "rss_peak_mb") is not None:
        rows.append(["node memory", f"{_get(node, 'rss', 'frames')} frames",
                     f"peak RSS {fmt(_get(node, 'rss', 'rss_peak_mb'), 4)} MB, second-half growth "
                     f"{fmt(_get(node, 'rss', 'rss_second_half_growth_mb'), 3)} MB", "node.json"])
    syn = _load(results / "synthetic.json")
    if _get(syn, "median_fps") is not None:
        rows.append(["synthetic renderer", f"{syn.get('width')}x{syn.get('height')}",
                     f"{fmt(syn.get('median_fps'), 3)} frames/s wall ({fmt(syn.get('median_fps_cpu_time'), 3)} "
                     "frames/s of CPU time)", "synthetic.json"])
    if not rows:
        return []
    return ["## The whole picture", "", "One row per headline number; the sections below have the details "
            "(all on the CPU described above, shared with other jobs, so times are pessimistic).", ""] + \
        table(["benchmark", "configuration", "result", "from bench/results/"], rows) + [""]


# ---------------------------------------------------------------------------------------------- fisheye


def fisheye_section(doc: dict[str, Any]) -> list[str]:
    """bench/results/fisheye.json (bench/bench_fisheye.py): fisheye step time against pinhole, accuracy per model."""
    out = ["## Fisheye camera models (UCM, EUCM, Double Sphere)", "", mark("bench/results/fisheye.json", doc), "",
           f"From `bench/results/fisheye.json`: `{doc.get('command', 'bench/bench_fisheye.py')}`"
           + (" (online section: `--only-online`)" if doc.get("online") else "") + ".", ""]
    k, full = doc.get("kstep_ms") or {}, doc.get("full_step_ms") or {}
    online = doc.get("online") or {}
    rnd = online.get("round_ms_per_step") or {}
    models = [m for m in ("pinhole", "ucm", "eucm", "ds") if m in k or m in rnd]
    if models:
        base = k.get("pinhole")
        rows = [[m, k.get(m), f"{fmt(k[m] / base, 3)}x" if base and k.get(m) else None, full.get(m), rnd.get(m),
                 (doc.get("render_ms") or {}).get(m)] for m in models]
        out += ["### Step time against pinhole", "",
                f"K-only step: loss forward + backward with true depth and pose at {doc.get('size')} (what the camera "
                f"model changes); full training step: {doc.get('full_step_size', '—')}; online round: the "
                f"OnlineCalibrator's time per fine-tuning step at net {online.get('net', '—')} (true depth and pose, "
                f"so no depth net); render: one synthetic frame at {doc.get('render_size')}.", ""]
        out += table(["camera model", "K-only step ms", "vs pinhole", "full train step ms", "online ms/step",
                      "render ms"], rows) + [""]
    acc = doc.get("accuracy") or {}
    if acc:
        rows = []
        for level, per in acc.items():
            for m, r in per.items():
                shape = ", ".join(f"{n[:-4]} {fmt(v, 3)} %" for n, v in r.items() if n.endswith("_pct") and n != "fx_pct")
                rows.append([level.replace("nominal_error_", ""), m, r.get("fx_pct"), r.get("cx_px"), r.get("cy_px"),
                             shape or "—", r.get("evals"), r.get("wall_s")])
        out += ["### Accuracy per model: K-only with true depth and pose", "",
                "LBFGS on the intrinsics alone over a synthetic `turns` sequence (true range depth, true pose, image "
                "circle measured from the frames), from a nominal off by the given fraction in fx, fy, 1 px in cx, "
                "cy and 0.02 in each shape parameter. Errors of the result.", ""]
        out += table(["nominal error", "model", "fx %", "cx px", "cy px", "shape", "evaluations", "wall s"], rows)
        out += [""]
    eq = doc.get("equidistant_fit") or {}
    if eq:
        rows = [[m, r.get("size"), r.get("fov_deg"), r.get("kb_rms_px"), r.get("back_rms_px"),
                 r.get("back_max_param_rel_err")] for m, r in eq.items()]
        out += ["### Published form: equidistant (Kannala-Brandt) fit", "",
                "The node publishes a fisheye as `equidistant` K, D fitted over the valid field of view; residual "
                "of that fit, and of converting it back to the native model (what a nominal equidistant "
                "camera_info goes through).", ""]
        out += table(["model", "size", "fov °", "fit RMS px", "back-conversion RMS px", "back max rel. param err"],
                     rows) + [""]
    runs = online.get("runs") or {}
    if runs:
        rows = [[name, r.get("fx_pct"), r.get("cx_px"), r.get("cy_px"),
                 ", ".join(f"{n[:-4]} {fmt(v, 3)}" for n, v in r.items() if n.endswith("_abs")),
                 f"{r.get('accepted')}/{r.get('rounds')}", r.get("wall_s")]
                for name, r in {**runs, **(online.get("replay_cli") or {})}.items()]
        out += ["### The online calibrator on a fisheye sequence (the replay path)", "",
                f"OnlineCalibrator (camera_model {online.get('camera_model')}, replay's schedule, net "
                f"{online.get('net')}) on a synthetic `turns` sequence at {online.get('size')}, "
                f"{online.get('frames')} frames, nominal fx {fmt(online.get('nominal_fx_error_pct'), 3)} % off "
                "(converted from its equidistant camera_info), with the bundled model "
                f"(`{Path(str(online.get('model', ''))).name}`, trained on pinhole images only) or with ground "
                "truth handed to add_frame. Final published errors (shape: absolute).", ""]
        out += table(["depth / pose", "fx %", "cx px", "cy px", "shape", "accepted / rounds", "wall s"], rows) + [""]
        dq = online.get("depth_absrel") or {}
        if dq:
            out += ["Why the bundled model fails here: its depth (median-scaled, sky excluded) has AbsRel "
                    + "; ".join(f"{fmt(r.get('absrel'), 3)} on {m} images ({r.get('image')} at net {r.get('net')})"
                                for m, r in dq.items())
                    + ". With true depth the PnP-on-rays start gets part of the way, with true depth and pose the "
                    "same calibrator converges; the pose-net start (no PnP) never passes the gate.", ""]
    return out


def error_time_section(doc: dict[str, Any], times: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 6.0)) -> list[str]:
    """bench_node.py's error part: the published fx error at a few stream times, per seed and nominal error."""
    rows = []
    for r in doc["runs"]:
        series = r.get("series") or []
        at = []
        for t in times:
            before = [x for x in series if x["t"] <= t + 1e-6]
            at.append(_pm(before[-1]["fx_pct"]) if before else "—")
        first = next((x["t"] for x in series if x.get("accepted")), None)
        e = r.get("final_error") or {}
        rows.append([r["seed"], f"{100 * r['nominal_error']:.0f}", *at, fmt(first, 3),
                     _pm(e.get("fx_pct")), _pm(e.get("cx_px"), 1), _pm(e.get("cy_px"), 1), r.get("accepted"),
                     fmt(r.get("wall_s"), 3)])
    head = ["seed", "nominal %", *[f"fx % at {t:g} s" for t in times], "first accept s", "final fx %",
            "final cx px", "final cy px", "accepted", "wall s"]
    return (["## Calibration error against stream time (synthetic turns)", "",
             f"From `bench/results/node.json` (made by `{doc.get('command', 'python bench/bench_node.py')}`): "
             f"`selfcal replay`'s OnlineCalibrator over {doc.get('frames')}-frame bags at 10 Hz, "
             "launch_configs/synthetic.yaml; the published K's fx error at each stream time.", ""]
            + table(head, rows))


def _load(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


# ---------------------------------------------------------------------------------------------- file


def render(results: Path, compare_path: Path | None = None) -> str:
    compare_path = compare_path or results / "compare.json"
    doc = json.loads(compare_path.read_text()) if compare_path.is_file() else None
    meta = (doc or {}).get("meta", {})
    lines = ["# Benchmarks", "",
             "Generated by `bench/compare.py` (do not edit by hand: rerun it). Regenerate everything with",
             "", "```bash", ".venv/bin/python bench/compare.py            # full: ~15 min on 2 cores",
             ".venv/bin/python bench/compare.py --quick    # ~3 min", "```", "",
             "Only re-render this file from the JSONs: `.venv/bin/python bench/report.py`.", ""]
    if meta:
        lines += [f"- date: {meta.get('date')}; command: `{meta.get('command')}`"
                  f"{' (quick)' if meta.get('quick') else ''}; total {fmt(meta.get('total_wall_s'), 3)} s",
                  f"- machine: {meta.get('cpu')}, {meta.get('cores')} cores, {meta.get('mem_gb')} GB, "
                  f"{meta.get('os')}; CUDA: {fmt(meta.get('cuda'))}",
                  f"- versions: Python {meta.get('python')}, torch {meta.get('torch')}, pycolmap "
                  f"{meta.get('pycolmap')} ({meta.get('colmap')}), numpy {meta.get('numpy')}, OpenCV "
                  f"{meta.get('opencv')}; git {meta.get('git') or '?'}",
                  "- timings: the CPU is shared with other jobs while these ran (1-min load average "
                  f"{fmt(meta.get('load_average_1min'), 3)} at the start, {fmt(meta.get('load_average_1min_end'), 3)}"
                  f" at the end, on {meta.get('cores')} cores), so wall times are noisy; summaries are medians, "
                  "and a single row's time is indicative only.", ""]
        lines += overview_section(results, doc)
        lines += compare_section(doc)
        lines += by_motion_section(doc)
        lines += diagnosis_section(doc.get("diagnosis"))
        lines += notes_section()
    else:
        lines += [f"(no {compare_path.name} yet: run bench/compare.py)"]
    for name, heading, command in OTHER_RESULTS:
        path = results / name
        lines.append("")
        if not path.is_file():
            lines += [f"## {heading}", "", f"(`bench/results/{name}` not present: run `{command}`)"]
            continue
        try:
            other = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            lines += [f"## {heading}", "", f"(`bench/results/{name}` unreadable: {e})"]
            continue
        lines += generic_section(other, heading, f"bench/results/{name}", command)
    node = _load(results / "node.json")
    if isinstance(node, dict) and _get(node, "error_vs_time", "runs"):
        lines += [""] + error_time_section(node["error_vs_time"])
    fisheye = _load(results / "fisheye.json")
    if isinstance(fisheye, dict):
        lines += [""] + fisheye_section(fisheye)
    # Any other benchmark's JSON (a new bench script) is shown too, so nothing in results/ goes unreported.
    known = {n for n, _, _ in OTHER_RESULTS} | {compare_path.name, "fisheye.json"}
    for path in sorted(results.glob("*.json")):
        if path.name in known or path.name.startswith("."):
            continue
        other = _load(path)
        if other is not None:
            # the command a results file records is what made it; the script name is only a guess
            script = (other.get("command") if isinstance(other, dict) and other.get("command")
                      else f"bench/bench_{path.stem}.py")
            lines += [""] + generic_section(other, f"{path.stem} benchmark", f"bench/results/{path.name}", script)
    return "\n".join(lines).rstrip() + "\n"


def write_benchmarks(path: Path, results: Path, compare_path: Path | None = None) -> None:
    text = render(results, compare_path)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(text)
    tmp.replace(path)


if __name__ == "__main__":
    write_benchmarks(REPO / "BENCHMARKS.md", BENCH / "results")
    print(f"wrote {REPO / 'BENCHMARKS.md'}")
    sys.exit(0)
