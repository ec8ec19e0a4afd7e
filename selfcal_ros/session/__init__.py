"""The ROS-free session layer shared by the node and the replay: the running service (`CalibrationSession`:
frames in, rounds, persistence, requests), its round schedule, thread supervisor, log and /diagnostics values.
`node.py` wires it to ROS; a researcher can drive it without rclpy."""
from selfcal_ros.session.frames import FrameQueue
from selfcal_ros.session.runtime import CalibrationSession
from selfcal_ros.session.schedule import RoundSchedule
from selfcal_ros.session.store import CalibrationStore, Resumed, default_calibration_file
from selfcal_ros.session.supervisor import Supervisor, parse_failpoints

__all__ = ["CalibrationSession", "CalibrationStore", "FrameQueue", "Resumed", "RoundSchedule", "Supervisor",
           "default_calibration_file", "parse_failpoints"]
