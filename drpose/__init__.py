"""drpose: category-level 6D pose and size estimation (DR-Pose) in pure PyTorch.

Importing the package is cheap; heavy members load on first use.
"""
__version__ = "0.1.0"

__all__ = ["PoseEstimator", "__version__"]


def __getattr__(name):
    if name == "PoseEstimator":
        from drpose.estimator import PoseEstimator

        return PoseEstimator
    raise AttributeError(name)
