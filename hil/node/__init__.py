"""The two nodes of a split loop over a real link: :mod:`hil.node.robot` (the drive, its
observers and safety) and :mod:`hil.node.master` (the controller, the estimator and the
compensation); :mod:`hil.node.common` holds what they share."""
