"""Part 2 of the NN service: MC-dropout prediction with calibrated keypoint covariances (PK-ROKED section IV).

- covariance: the four covariance methods and the crop/resize -> image transform (plain numpy);
- mc_dropout: shared-trunk MC dropout (prefix once, suffix t times) and the naive reference;
- hetero: the heteroscedastic log-variance head's Gaussian NLL loss;
- passes: the t passes of one input decoded to arrays, and their uncalibrated covariances;
- calibration: one covariance scale per method, fitted on a held-out split (on passes' arrays);
- predict: predict_keypoints, the numerical core of the predict op.

Modules here import their siblings by name (from .covariance import ...), never this package (from . import
...), so that this file's imports make no cycle.
"""

from nn_server.uncertainty.calibration import Calibration, fit_calibration
from nn_server.uncertainty.covariance import METHODS, to_image_frame
from nn_server.uncertainty.hetero import hetero_loss
from nn_server.uncertainty.predict import predict_keypoints

__all__ = ["METHODS", "Calibration", "fit_calibration", "hetero_loss", "predict_keypoints", "to_image_frame"]
