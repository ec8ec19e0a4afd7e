# The fault table of RELIABILITY.md: per row the case, the expected behaviour and the tests (markdown;
# `file.py::test` names, `::test` for another test of the same file, 'same test' for the row above).
# bench/reliability.py renders it with the result of the last run of those tests.
- section: input
  rows:
  - id: '1'
    case: unsupported encoding (`yuv422`)
    expected: 'frame dropped: `dropping image: unsupported image encoding ''yuv422'' (supported: …)`, `decode_errors`
      +1, K unchanged'
    tests: '`test_reliability_input.py::test_unsupported_and_changing_encodings`; live: `test_node_services.py::test_bad_input_is_logged_and_survived`'
  - id: '2'
    case: encoding changes mid-stream (rgb8 → bgr8 → mono8)
    expected: every supported encoding decodes to RGB and is used; one info line per change
    tests: '`test_reliability_input.py::test_unsupported_and_changing_encodings`'
  - id: '3'
    case: image size changes
    expected: K rescaled to the new size and republished, buffer restarted, one line. A different aspect ratio (probably
      another camera mode, a crop) also gets a warning
    tests: '`test_reliability_input.py::test_size_changes_rescale_k_and_other_aspect_is_flagged`; live: `test_node_services.py::test_bad_input_is_logged_and_survived`'
  - id: '4'
    case: empty / zero-size / truncated image, step too small, empty or garbage compressed image, compressedDepth
    expected: dropped with one line, `decode_errors` counted, K unchanged
    tests: '`test_reliability_input.py::test_empty_zero_size_and_truncated_images`'
  - id: '5'
    case: NaN / inf / zero / negative K in the nominal camera_info
    expected: ignored with one line. Nothing derived from it is published. Images wait for a valid nominal. A later bad
      one does not replace a good one
    tests: '`test_reliability_input.py::test_bad_nominal_camera_info_is_ignored` (4 cases); live (NaN): `test_node_services.py::test_bad_input_is_logged_and_survived`'
  - id: '6'
    case: K all zero, P valid
    expected: P is used (the ROS convention)
    tests: '`test_reliability_input.py::test_zero_k_with_valid_p_uses_p`'
  - id: '7'
    case: duplicate frame (same stamp)
    expected: ignored
    tests: '`test_reliability_input.py::test_timestamps_duplicate_backwards_and_jump`'
  - id: '8'
    case: timestamps go backwards (bag loop)
    expected: buffer restarted, one line; a second loop within a minute is counted, not logged
    tests: 'same test; live: `test_node_services.py::test_bad_input_is_logged_and_survived`'
  - id: '9'
    case: timestamps jump forward (gap)
    expected: no triplet spans a gap longer than `max_time_gap_s`
    tests: '`test_reliability_input.py::test_timestamps_duplicate_backwards_and_jump`'
  - id: '10'
    case: black, white, over-exposed frame (> 90 % of pixels clipped)
    expected: 'rejected before the calibrator (`rejected_frames`), one line. Never a keyframe: the keyframe selector''s
      pixel-difference fallback would take a black frame for large motion'
    tests: '`test_reliability_input.py::test_black_saturated_and_frozen_frames_never_become_keyframes`'
  - id: '11'
    case: frozen frames (same picture, new stamps)
    expected: not keyframes (no motion)
    tests: same test
  - id: '12'
    case: vehicle stationary for minutes (3 min at 30 Hz, sensor noise)
    expected: 'no keyframes; rounds stop after `idle_rounds`; nothing published; buffer and queue bounded; diagnostics
      say `no motion for N s: holding the published K`'
    tests: '`test_reliability_input.py::test_stationary_vehicle_for_minutes_holds_k_and_stays_bounded`'
  - id: '13'
    case: camera bumped mid-run (K truly changes)
    expected: detected; re-converges within a bounded time
    tests: '`test_calibrator.py::test_camera_bump_reconverges` (known depth and poses; focal -8 % mid-run): the FIFO
      buffer (`buffer_size` triplets) bounds how long pre-bump frames count; re-converged within 2 % in ≤ 30 keyframes
      with a 10-triplet buffer'
  - id: '14'
    case: a flood of distinct bad messages
    expected: log and memory bounded (≤ 64 remembered kinds, bounded recent-log)
    tests: '`test_reliability_input.py::test_a_flood_of_distinct_bad_messages_keeps_the_log_and_memory_bounded`'
  - id: '15'
    case: unexpected exception on one frame (a bug, not bad input)
    expected: that frame skipped, one ERROR line, `frame_errors` +1, the thread goes on
    tests: '`test_reliability_input.py::test_an_unexpected_error_on_one_frame_skips_only_that_frame`'
- section: files
  rows:
  - id: '16'
    case: calibration YAML empty / truncated / garbage / binary / NaN / not a mapping, at start-up
    expected: set aside as `<file>.corrupt` (bytes kept), one line; start from the nominal; the next save writes a good
      file
    tests: '`test_reliability_files.py::test_unusable_calibration_file_at_start_is_set_aside` (6 cases); live: `test_node_services.py::test_corrupt_calibration_file_is_set_aside`'
  - id: '17'
    case: temp file left by a save killed mid-write
    expected: removed at start-up; the intact file is resumed
    tests: '`test_reliability_files.py::test_interrupted_save_leftovers_are_removed_and_the_file_resumed`'
  - id: '18'
    case: calibration file unwritable (its folder is a file; the path is a directory)
    expected: 'one ERROR line at start-up; WARN on diagnostics; K still published; `~/save` answers `save failed: …`
      in one line'
    tests: '`test_reliability_files.py::test_unwritable_calibration_file_is_reported_at_start_and_on_save` (2 cases)'
  - id: '19'
    case: disk full / I/O error during a save
    expected: the old file is intact and no temp file is left; WARN and `save_errors`; the next save after recovery succeeds
      and clears it
    tests: '`test_reliability_files.py::test_save_failure_keeps_the_old_file_and_recovers` (2 cases)'
  - id: '20'
    case: '`model_path` is garbage / empty / a plain pickle with code / a torch file with code / a bare state_dict /
      missing'
    expected: 'refused, because the checkpoint is read with `weights_only=True` and the payload never runs: `no recalibration:
      … is not a selfcal_ros checkpoint (UnpicklingError)`, one line. The node stays up, serves the persisted or nominal
      K, ERROR on diagnostics'
    tests: '`test_reliability_files.py::test_bad_model_file_is_refused_and_the_saved_k_still_served` (6 cases); live:
      `test_reliability_files.py::test_pickled_model_live_node_stays_up_and_publishes`'
  - id: '21'
    case: 'parameter file: wrong type, NaN, out of range, net size not a multiple of 32, wrong layout (a list, a node
      without `ros__parameters`)'
    expected: 'the node refuses to start: exit 2, exactly one line naming the parameter and the rule. A node running
      with settings other than the ones asked for is worse than one that does not start; the file on disk is untouched'
    tests: '`test_reliability_files.py::test_params_file_wrong_type_range_or_layout_is_one_line` (7 cases); `test_package.py::test_bad_parameter_is_refused_in_one_line`,
      `::test_bad_params_file_is_refused_in_one_line`'
  - id: '22'
    case: 'parameter file: int where a float is meant (`lr_pose: 1`); an unknown name (typo)'
    expected: taken as 1.0; a warning `unknown parameter 'stabilty_tol' ignored` (rclpy ignores unknown names silently)
    tests: '`test_reliability_files.py::test_params_file_int_for_float_is_taken_and_unknown_name_warned`'
  - id: '23'
    case: '`ros2 param set` out of range / read-only at run time'
    expected: refused with the reason; the node is unchanged
    tests: '`test_node_services.py::test_reset_returns_to_nominal_and_save_writes_file`'
  - id: '24'
    case: '`selfcal replay --params` with the same mistakes'
    expected: the same checks, one line
    tests: '`test_reliability_files.py::test_replay_params_file_is_checked_the_same_way` (4 cases)'
  - id: 24b
    case: 'a bag cut mid-file (power loss while recording: no summary, no footer, a chunk cut short)'
    expected: '`selfcal replay` and `selfcal play` read the complete chunks before the cut (mcap''s stream reader) and
      warn once: `bag … was cut mid-file …: read N /camera/image_raw messages from its complete chunks, M of T lost`
      (T from metadata.yaml); a file with no complete message is refused in one line'
    tests: '`test_bags.py::test_a_bag_cut_mid_chunk_is_read_up_to_the_cut_with_one_warning`, `test_bags.py::test_bad_bags_give_one_clear_user_error`'
- section: faults
  rows:
  - id: '25'
    case: exception in the worker thread (a round)
    expected: the thread ends; ERROR on /diagnostics with the fault; the last good K still published and on disk; the
      watchdog restarts the thread (backoff); `worker_restarts` counted; OK again after a good round
    tests: 'in-process: `test_reliability_faults.py::test_thread_faults_are_error_then_restarted_and_k_kept`; live (failpoint):
      `test_reliability_faults.py::test_live_worker_faults_then_sigkill_then_sigterm`'
  - id: '26'
    case: exception in the ingest thread
    expected: the same, `ingest_restarts`
    tests: '`test_reliability_faults.py::test_thread_faults_are_error_then_restarted_and_k_kept`'
  - id: 26b
    case: exception in an executor callback (diagnostics, camera_info, a service)
    expected: 'logged as ERROR (throttled), `callback_errors` counted; the executor and the node keep running; a service
      answers `success: false`'
    tests: '`test_reliability_faults.py::test_an_exception_in_an_executor_callback_does_not_stop_the_node`'
  - id: '27'
    case: diverging estimate (non-finite loss in the middle of a round)
    expected: 'the round is rolled back to the learning state from before it and held as `hold: diverged …`; K unchanged;
      the next round learns again. Node: WARN on diagnostics, `diverged` counted, nothing published'
    tests: 'core: `test_reliability_faults.py::test_diverging_round_rolls_back_and_keeps_k` (child process). Node side:
      `::test_node_reports_a_diverged_round_and_publishes_nothing`'
  - id: 27b
    case: NaN depth map (a broken depth backend, fp16 overflow)
    expected: no crash; nothing accepted; K and the learning state stay finite; under the default estimator the learned
      path drops the triplets with a non-finite depth from the buffer before any step, with one event
    tests: '`test_reliability_faults.py::test_nan_depth_does_not_crash_and_keeps_k`'
  - id: '28'
    case: SIGKILL or SIGTERM in the middle of a save
    expected: 'the file on disk is the old calibration until the rename and the new one after it, never a partial one;
      a temp file is left only before the rename (removed at start-up, row 17). Deterministic: the writer process is
      killed at each fail point (temp written but not synced, synced but not renamed, renamed but the folder not synced),
      each signal'
    tests: '`test_reliability_faults.py::test_a_kill_at_each_point_of_a_save_leaves_the_old_or_the_new_file` (6 cases)'
  - id: '29'
    case: SIGKILL of the node (OOM, power cut) then restart
    expected: the restarted node publishes the last saved K from its first moment
    tests: '`test_reliability_faults.py::test_live_worker_faults_then_sigkill_then_sigterm`'
  - id: '30'
    case: SIGTERM of the node (systemd, launch)
    expected: clean exit 0, no traceback, threads joined, file intact
    tests: same test
  - id: '31'
    case: power cut during a save
    expected: fsync of the file and of its folder before and after the rename. The rename semantics are tested by row
      28; a real power loss is not tested here
    tests: (row 28)
    untestable: true
- section: load
  rows:
  - id: '32'
    case: 30 Hz 1242x375 for 10 min while fine-tuning
    expected: queue bounded (high-water mark ≤ `queue_size`); RSS after warm-up flat within 5 %; executor never blocked
      (watchdog lateness < 100 ms); dropped frames reported
    tests: '`bench/bench_load.py` (below). Short harness in the suite: `test_reliability_load.py::test_load_harness_short_run`'
    bench: load
