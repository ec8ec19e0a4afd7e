"""A synthetic sequence through the product's replay, for the probes (bench/true_depth_probe.py,
learned_scan.py, supersample_probe.py). Kept out of measure.py: every bench imports that, and a result's freshness
follows the selfcal_ros/ files its bench imports (bench/freshness.py)."""
from __future__ import annotations

from pathlib import Path


def replay_synthetic(seq, hook=None, **over) -> dict:
    """`selfcal_ros.replay.replay` of a synthetic sequence with launch_configs/synthetic.yaml on the CPU (and the
    parameters `over`) -> its report. hook(calibrator) -> calibrator, when given, sees (and may wrap) the
    calibrator the replay makes: the factory is patched for this replay only (a pool worker runs other cases
    after it)."""
    import tempfile

    import selfcal_ros.loading as loading
    from selfcal_ros.data.synthetic import write_bag
    from selfcal_ros.params import load_params_yaml
    from selfcal_ros.replay import replay

    repo = Path(__file__).resolve().parents[1]
    params = {**load_params_yaml(str(repo / "launch_configs" / "synthetic.yaml")), "device": "cpu", **over}
    make = loading.calibrator_from_params
    if hook is not None:
        loading.calibrator_from_params = lambda *a, **k: hook(make(*a, **k))
    try:
        with tempfile.TemporaryDirectory() as td:
            return replay(write_bag(seq, Path(td) / "b.mcap"), params)
    finally:
        loading.calibrator_from_params = make
