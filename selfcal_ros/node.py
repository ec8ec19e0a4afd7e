"""`recalibrator`: the ROS 2 node. A thin adapter: messages <-> core, parameters, services, diagnostics."""
from __future__ import annotations

import argparse
import sys

from selfcal_ros.errors import UserError

NODE_NAME = "recalibrator"


def _parse_cli(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="recalibrator",
        description="Online self-supervised camera recalibration node. Subscribes /camera/image_raw, "
        "/camera/image_raw/compressed and /camera/camera_info; publishes /camera/camera_info_calibrated and "
        "/diagnostics. ROS arguments go after --ros-args (e.g. --ros-args --params-file FILE -p name:=value).",
    )
    parser.add_argument("--print-config", action="store_true",
                        help="declare and print the parameters, then exit (a smoke run)")
    return parser.parse_args(argv)


def _check_params_files(argv: list[str]) -> None:
    """rcl reports a missing or broken --params-file with a traceback-worthy error; say it in one line instead."""
    import yaml

    for flag, path in zip(argv, argv[1:]):
        if flag != "--params-file":
            continue
        try:
            with open(path, encoding="utf-8") as f:
                yaml.safe_load(f)
        except OSError as e:
            raise UserError(f"cannot read parameter file {path}: {e.strerror}") from None
        except yaml.YAMLError as e:
            raise UserError(f"parameter file {path} is not valid YAML: {str(e).splitlines()[0]}") from None


def main(argv: list[str] | None = None) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node

    from selfcal_ros.ros_params import declare_all, make_set_callback

    argv = sys.argv if argv is None else argv
    try:
        _check_params_files(argv)
        args = _parse_cli(rclpy.utilities.remove_ros_args(argv)[1:])
        rclpy.init(args=argv)
    except UserError as e:
        print(f"recalibrator: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # rcl's RCLInvalidROSArgsError and kin: malformed --ros-args
        print(f"recalibrator: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    node = Node(NODE_NAME)
    code = 0
    try:
        params = declare_all(node)
        node.add_on_set_parameters_callback(make_set_callback(params.update))
        for name, value in params.items():
            node.get_logger().info(f"{name}: {value!r}")
        if not args.print_config:
            rclpy.spin(node)
    except UserError as e:
        print(f"recalibrator: error: {e}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
