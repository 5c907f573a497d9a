"""The fit's parameters (`Params`, the fit stage's: its fields are in the cache keys)."""

from __future__ import annotations

from dataclasses import dataclass

from visemesh.params_check import check_params
from visemesh.registration.deformation import FIT_METHODS


@dataclass(frozen=True)
class Params:
    method: str = "membrane"
    # stiffness schedule (dimensionless, per edge, relative to unit data weight per vertex)
    stiffness: tuple = (50.0, 20.0, 8.0, 3.0, 1.2, 0.5, 0.25, 0.1)
    iterations_per_step: int = 3
    lip_stiffness_scale: float = 0.35  # edges within lip_radius_mm of the lips
    lip_radius_mm: float = 12.0
    landmark_weight: float = 10.0  # per landmark, relative to one vertex's data term
    jaw_patch_share: float = 0.9  # of a jaw-line landmark's weight, spread over the
    jaw_patch_sigma_mm: float = 5.0  # ... outline about it (Gaussian; 0: its vertex alone)
    reverse_weight: float = 1.5  # the scan -> template term, per scan point
    reverse_points: int = 80000  # scan points the reverse term draws (cleanup keeps <= 80000)
    reverse_lips_only: bool = True  # reverse term only for vertices near the lips
    point_to_point: float = 0.0  # share of point-to-point in the data target
    data_neighbours: int = 4  # scan points averaged into each data target
    max_distance_mm: float = 12.0  # first step; falls to final_distance_mm
    final_distance_mm: float = 4.0
    max_normal_angle_deg: float = 60.0
    border_neighbours: int = 12
    border_fade_mm: float = 6.0  # data weight ramps from 0 at the scan border to 1
    icp_iterations: int = 25
    min_scan_points: int = 2000
    face_reach: float = 2.0  # the face region: the scan this many times the template skin's
    # reach from its nose tip, about the scan's (`face_region`)
    jaw_start: bool = True  # a viseme starts with its jaw turned to the opening
    jaw_start_with_landmarks: bool = False  # ... also when lip landmarks are given (to the
    # chin; off: the given lip landmarks open the lips
    # themselves, and the turn overshot)
    profile_landmarks: bool = True  # none given: lip landmarks from the scan (lip_features)
    profile_window_mm: float = 8.0  # ... each searched this far from its prediction
    profile_weight: float = 1.0  # ... weight of each, relative to a given landmark
    photo_landmarks: bool = True  # lip landmarks not given are looked for in the viseme's
    # photo (`photo_lips`) from a first fit's, and the viseme fitted again with them
    photo_max_move_mm: float = 6.0  # ... one found further than this from the first fit's
    # is not taken (a tongue or teeth over the lip in the photo, not the lip's edge)
    corner_stretch: bool = True  # ... a viseme's lips start stretched sideways to
    # the corners found (`stretch_to_corners`), and
    # the profiles off the midline are read that much
    # wider where the mouth widened
    free_space_weight: float = 1.0  # a lip vertex where the scanner saw past it is
    # pulled behind the lip edge that it saw (0: off)
    free_space_mm: float = 2.0  # ... seen this much further than the vertex
    free_space_reach_mm: float = 3.0  # ... from an edge at most this far (the scanner's view)
    # priors on the given lip landmarks' displacements (`lip_landmark_prior`; 0: off)
    lip_contour_smoothing: float = 0.25  # ... toward their contour neighbours'
    lip_symmetry: float = 0.3  # ... toward their mirrored left-right partner's
    lip_corner_pairing: float = 0.4  # ... outer and inner mouth corner toward each other
    lip_prior_tolerance_mm: float = 4.0  # ... a prior this far off weighs half
    lip_edge_share: float = 0.7  # an open mouth's 62 and 66 move this share of the
    # way to the lip's edge on the scan (0: off)
    lip_edge_opening_mm: float = 6.0  # ... where the given 62 and 66 are this far apart
    lips_apart_mm: float = 3.0  # inner-lip landmarks this far from their partner
    # across the opening are on its edge, not in the crease
    landmarks_onto_scan_mm: float = 2.0  # a given landmark this near the scan's surface is
    # moved onto it (0: off)
    rim_edge_weight: float = 2.0  # the lip-opening rim pulled to the lips' edges the
    # scanner saw (`lip_edges_in_view`; 0: off)
    rim_edge_window_mm: float = 6.0  # ... each looked for this far from its rim vertex
    rim_edge_jump_mm: float = 3.0  # ... past it the next sample is this much further

    def __post_init__(self) -> None:
        check_params(
            self,
            choices={"method": FIT_METHODS},
            counts=(
                "iterations_per_step",
                "reverse_points",
                "data_neighbours",
                "border_neighbours",
                "min_scan_points",
            ),
            non_negative=(
                "stiffness",
                "icp_iterations",
                "lip_stiffness_scale",
                "landmark_weight",
                "jaw_patch_sigma_mm",
                "reverse_weight",
                "border_fade_mm",
                "profile_weight",
                "free_space_weight",
                "free_space_mm",
                "free_space_reach_mm",
                "lip_edge_opening_mm",
                "lips_apart_mm",
                "landmarks_onto_scan_mm",
                "rim_edge_weight",
            ),
            positive=(
                "face_reach",
                "lip_radius_mm",
                "max_distance_mm",
                "final_distance_mm",
                "profile_window_mm",
                "lip_prior_tolerance_mm",
                "rim_edge_window_mm",
                "rim_edge_jump_mm",
            ),
            fractions=(
                "jaw_patch_share",
                "point_to_point",
                "lip_contour_smoothing",
                "lip_symmetry",
                "lip_corner_pairing",
                "lip_edge_share",
            ),
            ranges={"max_normal_angle_deg": (0, 180)},
        )
