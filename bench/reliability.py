"""RELIABILITY.md from the tests' own results: the fault table (`bench/reliability_table.yaml`) with each row's
result taken from one run of its tests (`bench/results/reliability.json`), inside the prose of
`bench/reliability_template.md`.

    python bench/reliability.py --run     # run the table's test files (pytest, junit XML), record, render
    python bench/reliability.py --junit suite.xml --command "..." [--commit C]   # record from a suite run instead
    python bench/reliability.py           # render from the recorded run only

A row passes when every test it names passed (all parametrised cases); a row whose test failed or did not run
says so. test_bench_harness.py checks that RELIABILITY.md is exactly this rendering.
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
from freshness import result_status, status  # noqa: E402
from measure import write_results  # noqa: E402

TABLE = REPO / "bench" / "reliability_table.yaml"
TEMPLATE = REPO / "bench" / "reliability_template.md"
RESULTS = REPO / "bench" / "results" / "reliability.json"
OUT = REPO / "RELIABILITY.md"
_NAME = re.compile(r"(test_\w+\.py)?::(test_\w+)")


def table() -> list[dict]:
    return yaml.safe_load(TABLE.read_text())


def row_tests(sections: list[dict]) -> dict[str, list[str]]:
    """Row id -> the "file.py::test" names its tests cell gives ('::test' takes the file named before it in the
    cell; 'same test' repeats the row above)."""
    out: dict[str, list[str]] = {}
    prev: list[str] = []
    for s in sections:
        for r in s["rows"]:
            names, file = [], None
            for f, t in _NAME.findall(r["tests"]):
                file = f or file
                names.append(f"{file}::{t}")
            if r["tests"].startswith("same test"):
                names = prev + names
            out[r["id"]] = names
            prev = names
    return out


def test_files(sections: list[dict]) -> list[str]:
    return sorted({n.split("::")[0] for names in row_tests(sections).values() for n in names})


def run_tests(files: list[str]) -> dict[str, str]:
    """pytest over `files` -> outcomes (parse_junit)."""
    with tempfile.TemporaryDirectory() as tmp:
        xml = Path(tmp) / "junit.xml"
        subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={xml}",
                        *(f"test/{f}" for f in files)], cwd=REPO)
        return parse_junit(xml)


def parse_junit(xml: Path) -> dict[str, str]:
    """A pytest junit XML -> {"file.py::test": "passed" | "failed" | "skipped"}; a parametrised test is failed
    when any case failed, skipped only when every case was."""
    out: dict[str, str] = {}
    rank = {"skipped": 0, "passed": 1, "failed": 2}          # the worst real outcome of its cases wins
    for case in ET.parse(xml).getroot().iter("testcase"):
        file = case.get("classname", "").split(".")[-1] + ".py"
        name = case.get("name", "").split("[")[0]
        state = ("failed" if case.find("failure") is not None or case.find("error") is not None
                 else "skipped" if case.find("skipped") is not None else "passed")
        key = f"{file}::{name}"
        if rank[state] >= rank[out.get(key, "skipped")]:
            out[key] = state
    return out


def _result(row: dict, names: list[str], outcomes: dict[str, str], load_goals: dict | None = None) -> str:
    if row.get("untestable"):
        return "not testable here"
    states = [outcomes.get(n, "not run") for n in names]
    if not names:
        return "no test"
    bad = [f"{n.split('::')[1]}: {s}" for n, s in zip(names, states) if s != "passed"]
    verdict = "pass" if not bad else "**" + "; ".join(bad) + "**"
    if row.get("bench") == "load" and load_goals is not None:
        missed = [k for k, v in load_goals.items() if not v]
        verdict += (" (the long run, Load below: every goal met)" if not missed
                    else f" (the long run, Load below: **{', '.join(missed)} missed**)")
    return verdict


FRESH = {"current": "current (the selfcal_ros/ code it ran is unchanged since)",
         "stale": "stale (the selfcal_ros/ code it ran changed since)",
         "unknown": "unknown here (this clone lacks that commit)"}


def render(sections: list[dict], run: dict, fresh: str | None = None) -> str:
    """The whole RELIABILITY.md from the table, the template and a recorded run; `fresh`: one of FRESH's keys
    (default: the run's commit against the code now)."""
    outcomes = run.get("outcomes", {})
    tests = row_tests(sections)
    load = json.loads(LOAD.read_text()) if LOAD.is_file() else None
    goals = load.get("goals", {}) if load is not None else None
    lines = ["| # | case | expected behaviour | test | result |", "|---|---|---|---|---|"]
    for s in sections:
        lines.append(f"| **{s['section']}** | | | | |")
        for r in s["rows"]:
            lines.append(f"| {r['id']} | {r['case']} | {r['expected']} | {r['tests']} | "
                         f"{_result(r, tests[r['id']], outcomes, goals)} |")
    counts: dict[str, dict[str, int]] = {}
    for name, state in outcomes.items():
        c = counts.setdefault(name.split("::")[0], {"passed": 0, "failed": 0, "skipped": 0})
        c[state] += 1
    fresh = FRESH[fresh or status(run.get("commit"))[0]]
    run_lines = ["## Test run", "",
                 f"Rendered by `python bench/reliability.py` from `bench/results/reliability.json`: "
                 f"`{run.get('pytest') or run.get('command', '?')}`, {run.get('date', '?')}, {run.get('machine', '?')} "
                 f"(load average {', '.join(f'{x:.2f}' for x in run.get('loadavg', []))}), commit "
                 f"`{str(run.get('commit'))[:7]}`: {fresh}. Counts are per test function (all its cases).", "",
                 "| file | tests | passed | failed | skipped |", "|---|---|---|---|---|"]
    for f in sorted(counts):
        c = counts[f]
        run_lines.append(f"| `{f}` | {sum(c.values())} | {c['passed']} | {c['failed']} | {c['skipped']} |")
    text = TEMPLATE.read_text().split("\n", 1)[1]      # less the template's own comment line
    return (text.replace("{{table}}", "\n".join(lines)).replace("{{test_run}}", "\n".join(run_lines))
            .replace("{{load}}", load_section(load) if load is not None else "(no load run recorded)"))


LOAD = REPO / "bench" / "results" / "load.json"


def load_section(d: dict) -> str:
    """The Load section's run line and table from bench/results/load.json (bench/bench_load.py)."""
    fresh = FRESH[result_status(d)[0]]
    sent, got = d["sent"], d["received"]
    peaks = ", ".join(f"{x:.0f}" for x in d.get("rss_window_peaks_mb", []))
    goals = d.get("goals", {})
    rows = [
        ("publisher QoS / the node's image_reliability", f"{d.get('publisher', 'best effort')} / auto"),
        ("frames sent / received by the node", f"{sent} / {got}"),
        ("lost before the node (middleware)", f"{d['lost_before_node']} ({100 * d['lost_before_node'] / sent:.0f} %)"),
        ("dropped by the node's queue (oldest first)", f"{d['dropped_queue']}"),
        ("queue high-water mark / bound", f"{d['queue_peak']} / {d['queue_size']}"),
        ("triplet buffer", f"{d['buffer']}"),
        ("frames into the calibrator / keyframes / rounds / steps",
         f"{d['calibrator_frames']} / {d['keyframes']} / {d['rounds']} / {d['steps']}"),
        ("image callback, median / p99 / max",
         f"{d['callback_ms_median']:.3f} / {d['callback_ms_p99']:.3f} / {d['callback_ms_max']:.1f} ms"),
        ("executor lag (watchdog lateness), p99 / max", f"{d['executor_lag_ms_p99']:.0f} / {d['executor_lag_ms_max']:.0f} ms"),
        (f"RSS after {d.get('warmup_s', 0):.0f} s of warm-up, end", f"{d['rss_after_warmup_mb']:.0f}, {d['rss_end_mb']:.0f} MB"),
        (f"RSS peak per {d.get('rss_window_s', 60)} s window after warm-up",
         f"{peaks} MB (growth {d['rss_peak_growth_after_warmup_pct']:+.2f} %)"),
        ("thread faults / restarts", f"{d.get('fault') or 0} / {d.get('worker_restarts', 0) + d.get('ingest_restarts', 0)}"),
        ("node alive at the end; final state", f"{d['node_alive_at_end']}; {d.get('state', '?')}"),
        ("goals (bench_load.py)", ", ".join(f"{k} {'yes' if v else '**no**'}" for k, v in goals.items())),
    ]
    head = (f"Command: `{d.get('command', '?')}`, {d.get('date', '?')}, commit `{str(d.get('commit'))[:7]}`: {fresh}; "
            f"{d.get('machine', '')}, 1-min load average {d['loadavg_start'][0]:.1f} at the start and "
            f"{d['loadavg_end'][0]:.1f} at the end; the {d.get('model', 'bundled')} model, "
            f"{d['width']}x{d['height']} rgb8 at {d['rate_hz']:.0f} Hz for {d['seconds']:.0f} s.")
    return "\n".join([head, "", f"| | {d['seconds']:.0f} s, fine-tuning |", "|---|---|",
                      *(f"| {a} | {b} |" for a, b in rows)])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="store_true", help="run the table's test files first and record the run")
    ap.add_argument("--junit", metavar="XML", help="record the outcomes of an existing pytest --junitxml run "
                    "(e.g. the whole suite's) instead of running; --command says what ran")
    ap.add_argument("--command", default="", help="with --junit: the pytest command that wrote it")
    ap.add_argument("--commit", default="", help="with --junit: the commit that run was at (default: HEAD)")
    a = ap.parse_args()
    sections = table()
    files = test_files(sections)
    if a.run or a.junit:
        outcomes = run_tests(files) if a.run else parse_junit(Path(a.junit))
        outcomes = {k: v for k, v in outcomes.items() if k.split("::")[0] in files}
        run_at = {}
        if a.junit and a.commit:      # the header's commit is HEAD's; the run may have been at an earlier one
            run_at["commit"] = subprocess.run(["git", "rev-parse", a.commit], cwd=REPO, capture_output=True,
                                              text=True, check=True).stdout.strip()
        write_results(RESULTS, "bench/reliability.py", files=files, outcomes=outcomes,
                      **({"pytest": a.command} if a.junit else {}), **run_at)
    OUT.write_text(render(sections, json.loads(RESULTS.read_text())))
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
