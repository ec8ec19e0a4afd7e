"""The calibrator's parts (docs/DESIGN.md §2): the front end (frontend.py, tracks.py), the estimators behind one
protocol (estimators/: window over window_estimator.py and window_ba.py, triplet bundle, photometric), the nets and
their caches (nets.py), the learned path (learning.py, learned.py), the state of K (state.py) and the config."""
