"""Networks: ResNet encoder, depth and pose decoders, IntrinsicNet."""
from selfcal_ros.core.networks.depth import DepthDecoder
from selfcal_ros.core.networks.intrinsics import IntrinsicNet
from selfcal_ros.core.networks.pose import PoseDecoder
from selfcal_ros.core.networks.resnet import ResnetEncoder

__all__ = ["ResnetEncoder", "DepthDecoder", "PoseDecoder", "IntrinsicNet"]
