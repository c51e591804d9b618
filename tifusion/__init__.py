"""tifusion: reconstruct a moving human from RGB-D video with surfels, a deformation graph and an
SMPL-format body, on Taichi (CUDA or CPU).

Call ``tifusion.init(arch="auto")`` once, then build models and pipelines::

    import tifusion
    tifusion.init("auto")
    body = tifusion.SMPLModel.builtin()
    out = body.forward(betas, pose, trans)      # out.vertices (N,3) metres

    seq = tifusion.io.open_sequence("folder")
    fusion = tifusion.SurfelFusion(tifusion.Config(), seq.intrinsics)
    fusion.run(seq)                             # or fusion.process(frame) per frame
"""

from .runtime import current_arch, init

__version__ = "0.1.0"

__all__ = ["init", "current_arch", "SMPLModel", "SurfelFusion", "Reconstructor", "Config", "__version__"]


def __getattr__(name):
    # Lazy so that `import tifusion` stays cheap and never touches Taichi state.
    if name == "SMPLModel":
        from .body.model import SMPLModel

        return SMPLModel
    if name == "SurfelFusion":
        from .surfel_fusion import SurfelFusion

        return SurfelFusion
    if name == "Reconstructor":
        from .reconstructor import Reconstructor

        return Reconstructor
    if name == "Config":
        from .config import Config

        return Config
    raise AttributeError(f"module 'tifusion' has no attribute {name!r}")
