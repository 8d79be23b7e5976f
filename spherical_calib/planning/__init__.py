"""Planning the pictures (SPEC §6): predict the accuracy before shooting, choose the poses.

- :mod:`.scene`: the set-up (camera, board, mechanism, expected placement, prior information);
- :mod:`.information`: corner-level Fisher information of a picture and the design criteria;
- :mod:`.constraints`: which poses show the whole board, facing the camera, under placement
  errors;
- :mod:`.design`: greedy start, Fedorov exchange, travel-minimising order;
- :mod:`.plan`: :func:`plan_pictures`, :func:`predict`, :func:`compare_setups`;
- :mod:`.report`: the self-contained plan.html and plan.csv.

This layer sits above calibration (like :mod:`spherical_calib.workflow`); it uses the vision
layer's camera and board descriptions but never cv2 itself.
"""

from spherical_calib.planning.constraints import (
    Constraints,
    PlacementMargin,
    resolve_placement,
    visibility,
)
from spherical_calib.planning.information import (
    CRITERIA,
    batch_is_calibratable,
    picture_information,
    pointing_sigma,
    undetermined_unknowns,
)
from spherical_calib.planning.plan import (
    Comparison,
    Plan,
    Prediction,
    candidate_grid,
    compare_setups,
    default_criterion,
    grid_over,
    pictures_needed,
    plan_pictures,
    predict,
)
from spherical_calib.planning.scene import (
    DEFAULT_SIGMA_PX,
    PlanningScene,
    default_scene,
    load_scene,
    scene_at,
    scene_from_result,
)

__all__ = [
    "CRITERIA",
    "Comparison",
    "Constraints",
    "DEFAULT_SIGMA_PX",
    "PlacementMargin",
    "Plan",
    "PlanningScene",
    "Prediction",
    "batch_is_calibratable",
    "candidate_grid",
    "compare_setups",
    "default_criterion",
    "default_scene",
    "grid_over",
    "load_scene",
    "pictures_needed",
    "picture_information",
    "plan_pictures",
    "pointing_sigma",
    "predict",
    "resolve_placement",
    "scene_at",
    "scene_from_result",
    "undetermined_unknowns",
    "visibility",
]
