"""`selfcal` with refine_distortion's k2 held at the nominal (k1 alone refined): a probe, not a product option.

The window solves plumb_bob's k1 and k2 together (`CalKind.prior`: k1, k2 free, the rest of D at 1e-6). This
wrapper tightens k2's prior to 1e-6 as well, in the solve and in the marginals the gate reads, and then runs the
CLI unchanged. bench_distortion.py --hold-k2 replays through it, to measure whether the focal's positive bias with
k1 free (bench/NOTES.md "Session 35") comes from the focal trading with k2.

    python bench/hold_k2.py replay BAG --report R.json --params P.yaml
"""
from __future__ import annotations

import sys

import numpy as np


def patch() -> None:
    """CalKind.prior with k2's sigma 1e-6 whenever k1, k2 are refined."""
    import gtsam
    from selfcal_ros.core.calib import window_ba

    def prior(self, cal, sigmas5: np.ndarray, radial: float | None = None):
        sig = np.r_[sigmas5, np.full(self.dim - 5, 1e-6)]
        if self.names:
            sig[5] = 1.0 if radial is None else radial      # k1 as before; k2 (sig[6]) stays held
        return (gtsam.PriorFactorCal3_S2 if self.lens is None else gtsam.PriorFactorCal3DS2)(
            window_ba.KEY_K(0), cal, gtsam.noiseModel.Diagonal.Sigmas(sig))

    window_ba.CalKind.prior = prior


if __name__ == "__main__":
    patch()
    from selfcal_ros.cli import main
    sys.exit(main(sys.argv[1:]))
