"""The evaluation report: one text table (depth metrics and K error side by side) and its JSON twin."""
from __future__ import annotations

from selfcal_ros.evaluate.metrics import METRIC_NAMES

_DEPTH_HEAD = {"abs_rel": "AbsRel", "sq_rel": "SqRel", "rmse": "RMSE", "rmse_log": "RMSElog",
               "a1": "d<1.25", "a2": "d<1.25^2", "a3": "d<1.25^3"}
_K_HEAD = {"fx_pct": "fx %", "fy_pct": "fy %", "cx_px": "cx px", "cy_px": "cy px"}


def format_table(depth: dict[str, dict], intrinsics: dict | None, title: str = "") -> str:
    """Rows: each group and 'all'; columns: the Eigen metrics, images, and the K error (the model has one K,
    so the error is the same on every row; it is shown on 'all'). Returns the table as text."""
    heads = ["set", *(_DEPTH_HEAD[k] for k in METRIC_NAMES), "images", *_K_HEAD.values()]
    rows = []
    names = sorted(k for k in depth if k != "all") + (["all"] if "all" in depth else [])
    if not names and intrinsics:
        names = ["all"]
    for name in names:
        m = depth.get(name)
        cells = [name, *(f"{m[k]:.4f}" if m else "-" for k in METRIC_NAMES), str(m["images"]) if m else "-"]
        if intrinsics and name == "all":
            e = intrinsics["error"]
            cells += [f"{e['fx_pct']:+.2f}", f"{e['fy_pct']:+.2f}", f"{e['cx_px']:+.2f}", f"{e['cy_px']:+.2f}"]
        else:
            cells += ["-"] * len(_K_HEAD)
        rows.append(cells)
    widths = [max(len(r[i]) for r in [heads, *rows]) for i in range(len(heads))]
    line = lambda cells: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    out = [title] if title else []
    out += [line(heads), line(["-" * w for w in widths]), *(line(r) for r in rows)]
    if intrinsics:
        l, t = intrinsics["learned"], intrinsics["truth"]
        out.append(f"K at {intrinsics['width']}x{intrinsics['height']}: learned fx={l['fx']:.2f} fy={l['fy']:.2f} "
                   f"cx={l['cx']:.2f} cy={l['cy']:.2f}; truth fx={t['fx']:.2f} fy={t['fy']:.2f} "
                   f"cx={t['cx']:.2f} cy={t['cy']:.2f}")
    return "\n".join(out)
