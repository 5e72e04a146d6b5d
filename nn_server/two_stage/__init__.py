"""The two-stage estimator: the model (a localiser and a crop keypoint network), its training data and
composites, the training session with the stream's view ring, and the NN service's ops for it."""
