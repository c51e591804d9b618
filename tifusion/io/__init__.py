"""RGB-D sequences on disk: readers for the tifusion, TUM RGB-D and VolumeDeform/SurfelWarp
layouts, and the writer of the tifusion layout.

    from tifusion.io import open_sequence
    seq = open_sequence("recordings/take1")          # layout detected
    for frame in seq.frames(prefetch=4):             # reads overlap the consumer's work
        frame.depth     # (H, W) float32 metres, 0 = no measurement
        frame.color     # (H, W, 3) uint8 RGB or None

Plain numpy and OpenCV: nothing here imports Taichi or launches a kernel.
"""

from .errors import (BadIntrinsicsError, BadJSONError, DepthFormatError, ImageReadError,
                     LayoutError, MissingFramesError, MissingIntrinsicsError, NoFramesError,
                     SequenceError, SequenceWarning, SizeMismatchError)
from .frames import Frame, Intrinsics
from .keypoints import BODY25_NAMES, COCO18_TO_BODY25, read_openpose_json
from .readers import (LAYOUTS, TUM_CAMERAS, TUM_DEPTH_SCALE, FramePrefetcher, Sequence,
                      associate_timestamps, open_sequence)
from .writer import SequenceWriter, quantize_depth

__all__ = [
    "open_sequence", "Sequence", "FramePrefetcher", "Frame", "Intrinsics", "SequenceWriter",
    "quantize_depth", "associate_timestamps", "read_openpose_json", "BODY25_NAMES",
    "COCO18_TO_BODY25", "LAYOUTS", "TUM_CAMERAS", "TUM_DEPTH_SCALE",
    "SequenceError", "MissingIntrinsicsError", "BadIntrinsicsError", "ImageReadError",
    "DepthFormatError", "SizeMismatchError", "MissingFramesError", "BadJSONError", "LayoutError",
    "NoFramesError", "SequenceWarning",
]
