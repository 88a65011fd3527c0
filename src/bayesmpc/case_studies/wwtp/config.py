"""The case study's whole configuration: one TOML file, defaults from the spec."""

from __future__ import annotations

from dataclasses import dataclass

from bayesmpc import MPCSettings
from bayesmpc.case_studies.wwtp.calibration import CalibrationSettings
from bayesmpc.case_studies.wwtp.case_study import MPC_SETTINGS
from bayesmpc.case_studies.wwtp.closed_loop import ClosedLoopSettings
from bayesmpc.case_studies.wwtp.data import DataSettings
from bayesmpc.case_studies.wwtp.evaluate import EvaluationSettings
from bayesmpc.case_studies.wwtp.plant import WWTPSettings
from bayesmpc.case_studies.wwtp.refine import RefineSettings
from bayesmpc.case_studies.wwtp.timing import TimingSettings
from bayesmpc.case_studies.wwtp.train import TrainingSettings
from bayesmpc.settings import Settings, setting


@dataclass(frozen=True)
class CaseStudyConfig(Settings):
    """Every setting of the wastewater case study, grouped by stage."""

    wwtp: WWTPSettings = setting(WWTPSettings(), "plant, disturbance, band and references")
    mpc: MPCSettings = setting(
        MPC_SETTINGS,
        "the MPC of every controller: weights, bounds, scales, horizon, chance constraint "
        "(its probability is also the campaign target) and, in [mpc.solver], the solver",
    )
    data: DataSettings = setting(DataSettings(), "training-data generation")
    training: TrainingSettings = setting(TrainingSettings(), "GP, sparse GP and BNN settings")
    evaluation: EvaluationSettings = setting(
        EvaluationSettings(), "test-set metrics, heat maps and open-loop step response"
    )
    closed_loop: ClosedLoopSettings = setting(ClosedLoopSettings(), "closed-loop comparison")
    timing: TimingSettings = setting(TimingSettings(), "computation-time study (spec section 8)")
    calibration: CalibrationSettings = setting(
        CalibrationSettings(), "back-off calibration by campaigns (bayesmpc calibrate)"
    )
    refine: RefineSettings = setting(
        RefineSettings(), "closed-loop data aggregation of the learned models (bayesmpc refine)"
    )


def load_config(path: str | None) -> CaseStudyConfig:
    """The default configuration, overridden by the TOML file at ``path`` if given."""
    return CaseStudyConfig() if path is None else CaseStudyConfig.from_toml(path)
