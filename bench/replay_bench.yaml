# `selfcal replay` parameters for bench/compare.py: the node's defaults except the replay schedule.
# Why: on this 2-core CPU a fine-tuning step costs ~0.5 s, so a node running in real time at 10 Hz fits about one
# round per 50 frames; replay's default (a round every 2 keyframes + 5 idle rounds) would make the full benchmark
# take over 20 minutes. A round every 3 keyframes keeps it within its ~15 min budget and is still far more
# training per frame than the node could do live on this machine.
recalibrator:
  ros__parameters:
    device: cpu
    keyframes_per_round: 3
    idle_rounds: 5
