"""Registration settings, grouped by the stage that reads them. Every group is a frozen
dataclass with the defaults the benchmarks measured (benchmarks/accuracy.py)."""

from __future__ import annotations

from dataclasses import dataclass, field

from echogui.core.shape_model import ShapeModelParams


@dataclass(frozen=True)
class FitParams:
    """Shared by every method: sampling, local ICP, the fitness score and what a plausible
    fit is (axes near the patient's, scale within bounds)."""

    voxel_m: float = 0.005               # crop and scan downsampling for features / ICP
    normal_radius_m: float = 0.015
    icp_distance_m: float = 0.010        # also the fitness inlier distance
    icp_iterations: int = 50
    fitness_threshold: float = 0.90      # template -> scan fitness (registration/__init__.py)
    scale_min: float = 0.5
    scale_max: float = 1.6
    seed: int = 0
    max_axis_angle_deg: float = 30.0     # a fit's head/anterior axes this far from the patient's: flipped
    coarse_voxel_m: float = 0.010
    coarse_distance_m: float = 0.03
    coarse_iterations: int = 30
    cost_cap_m: float = 0.015            # two-sided truncated cost
    footprint_cell_m: float = 0.01
    robust_kernel_m: float = 0.005       # Tukey: breasts that differ from the crop's do not drag the fit


@dataclass(frozen=True)
class AffineParams:
    """The regularised affine refinement after a similarity fit (template and atlases)."""

    enabled: bool = True
    iterations: int = 15
    regularisation: float = 0.2          # weight pulling the affine fit toward the similarity


@dataclass(frozen=True)
class PaperParams:
    """II-C of the paper: FPFH + FGR + ICP over template scales."""

    fpfh_radius_m: float = 0.025
    fgr_distance_m: float = 0.0075
    fgr_iterations: int = 64
    scales: tuple = (1.0, 1.1, 0.9)
    scale_step: float = 0.10
    max_scale_steps: int = 5


@dataclass(frozen=True)
class CPDParams:
    """Coherent point drift (off by default: measured not to help on the phantoms)."""

    beta_m: float = 0.06                 # smoothness length of the displacement field
    lam: float = 3.0
    w: float = 0.2                       # outlier / missing-data weight
    iterations: int = 30
    template_points: int = 400
    scan_points: int = 1200
    centres: int = 80
    margin_m: float = 0.012


@dataclass(frozen=True)
class TemplateParams:
    """The patient-frame template fit ('template', and the start of 'atlas')."""

    head_offsets_m: tuple = (-0.10, -0.05, 0.0, 0.05, 0.10)
    use_fgr_hypotheses: bool = False     # FGR guesses: same results on the phantoms, 2-3x slower
    refine_top: int = 2
    scales: tuple = (0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.15)
    project_along_anterior: bool = False  # p_T onto the skin along -anterior (PMI rule); measured: no gain
    projection_radius_m: float = 0.006
    nonrigid: bool = False               # CPD; measured not to help on the phantoms
    cpd: CPDParams = field(default_factory=CPDParams)


@dataclass(frozen=True)
class AtlasParams:
    """'atlas': every phantom started from the template's fit (core/registration/atlas_method.py)."""

    k: int = 5                        # atlases fused
    pitch_m: float = 0.005
    scales: tuple = (1.0,)            # relative scale search per atlas; (0.9, 1, 1.1): same picks, +1 s
    fusion: str = "median"            # 'median' (weighted geometric) | 'mean'
    weight_sigma_m: float = 0.002     # w = exp(-(c - c_min)^2 / 2σ^2) on the rms two-sided cost
    refine: int = 6                   # atlases taken past the coarse stage (time: ~0.1 s each)


@dataclass(frozen=True)
class MultiStartParams:
    """'multiatlas' (and the first stage of 'ours'): core/registration/multiatlas.py."""

    k: int = 5                            # atlases fused
    refine: int = 5                       # atlases taken past the start stage
    head_offsets_m: tuple = (-0.08, 0.0, 0.08)  # starts per atlas, along the head axis
    start_voxel_m: float = 0.020          # atlas and scan clouds of the start stage
    start_distance_m: float = 0.04
    start_iterations: int = 25
    scales: tuple = ()                    # relative scale search per refined atlas (): none
    fusion: str = "median"
    weight_sigma_m: float = 0.002
    threads: int = 2                      # independent per-atlas jobs; each Open3D call single-threaded
    pitch_m: float = 0.005
    refine_coarse: bool = True            # ICP + affine on the coarse_voxel_m copy, not 5 mm: 3x faster
    fine_iterations: int = 30
    templates_as_atlases: bool = True     # the male/female templates join the phantoms as members


@dataclass(frozen=True)
class OursParams:
    """'ours': the chest shape model from starts along the trunk (registration/ours.py)."""

    coarse_voxel_m: float = 0.010         # the scan copy the starts are searched on
    start_step_m: float = 0.03            # chest-centre positions along the trunk
    start_margin_m: float = 0.06          # from the trunk's ends
    lateral_offsets_m: tuple = (-0.02, 0.0, 0.02)
    coarse_iterations: int = 10
    threads: int = 2                      # the starts' and the stiff fits run on this many threads
    coarse_distance_m: float = 0.06
    score_cap_m: float = 0.015            # truncation of the model-to-scan distance in the score
    distinct_m: float = 0.025             # refined starts at least this far apart
    refine: int = 3                       # starts given the full fit
    max_tilt_deg: float = 20.0            # a fit's {P} z this far off the anterior axis: not lying on the bed
    height_margin_m: float = 0.04         # chest centre this far beyond the members' heights above the bed
    coarse_modes: int = 6                 # shape directions free in the start search (0: rigid)
    locate_modes: int = 10                # ... in the fit that decides where the chest is
    pose_sigma_m: float = 0.015           # the full shape fit held this near the located pose
    pose_sigma_deg: float = 3.0
    locate_cost_weight_m: float = 0.02    # the located chest: min score + this x the stiff fit's cost
                                          # (tune family: 0.015-0.03 alike; 0 = the score alone)
    # The predicted error (uncertainty_m: the expected RMS error of the PMI along the skin)
    # and what converged means: see ours.placement_uncertainty. floor and temperature chosen
    # on the tune family, the bound on tune + validate, never on test: benchmarks/confidence.py.
    floor_m: float = 0.009                # the error on a chest the model explains without doubt
    score_temperature_m: float = 0.0003   # how much worse (in score) an alternative may be and still count
    converged_max_m: float = 0.0105       # converged: predicted error at most this (the promise: within 20 mm)


@dataclass(frozen=True)
class RegistrationParams:
    method: str = "ours"                 # a name of registration.METHODS
    atlas_exclude: tuple = ()            # bodies no atlas or shape model may use: leave-one-out
                                         # in benchmarks (the subject's own phantom); empty in real use
    fit: FitParams = field(default_factory=FitParams)
    affine: AffineParams = field(default_factory=AffineParams)
    paper: PaperParams = field(default_factory=PaperParams)
    template: TemplateParams = field(default_factory=TemplateParams)
    atlas: AtlasParams = field(default_factory=AtlasParams)
    multistart: MultiStartParams = field(default_factory=MultiStartParams)
    shape_model: ShapeModelParams = field(default_factory=ShapeModelParams)
    ours: OursParams = field(default_factory=OursParams)

    def excluded(self) -> tuple:
        """atlas_exclude as a tuple of names (a single name is accepted)."""
        ex = self.atlas_exclude
        return (ex,) if isinstance(ex, str) else tuple(ex or ())
