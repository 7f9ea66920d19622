"""opesel: the Python client of the opesel coordinator.

>>> import opesel
>>> client = opesel.Client("http://127.0.0.1:8080", token="secret")
>>> data = client.upload_dataset(opesel.Dataset.from_dataframe(df, gamma=0.99, features="x_"))
>>> study = client.submit(spec)             # or client.submit(preset="sepsis-demo-tabular")
>>> client.watch(study)                     # a progress bar per stage
>>> report = client.report(study)           # a DataFrame, one row per candidate
>>> opesel.plot(report)                     # the CLI's figures with matplotlib
"""

from .client import Client, Exchange
from .datasets import Dataset
from .errors import (
    ApiError,
    Conflict,
    CoordinatorUnreachable,
    DataError,
    DecodeError,
    InvalidInput,
    NotFound,
    OpeselError,
    Unauthorized,
    Unavailable,
)
from .models import (
    ArtifactInfo,
    CandidateReport,
    ChosenPolicy,
    ComputeReport,
    ConstantBehavior,
    DatasetInfo,
    EpsilonGreedyBehavior,
    EstimatorMetrics,
    FqiCandidate,
    FqiGrid,
    GateDecision,
    NetworkSettings,
    SelectionPlan,
    SimulateRequest,
    Simulation,
    Softening,
    StageProgress,
    StudyReport,
    StudySpec,
    StudyStatus,
    StudySummary,
    UndefinedCandidate,
    UniformBehavior,
    UploadedPolicies,
    UploadedPolicy,
)
from .figures import plot
from .policies import Policy

__version__ = "0.1.0"

__all__ = [
    "ApiError",
    "ArtifactInfo",
    "CandidateReport",
    "ChosenPolicy",
    "Client",
    "ComputeReport",
    "Conflict",
    "ConstantBehavior",
    "CoordinatorUnreachable",
    "DataError",
    "Dataset",
    "DatasetInfo",
    "DecodeError",
    "EpsilonGreedyBehavior",
    "EstimatorMetrics",
    "Exchange",
    "FqiCandidate",
    "FqiGrid",
    "GateDecision",
    "InvalidInput",
    "NetworkSettings",
    "NotFound",
    "OpeselError",
    "Policy",
    "SelectionPlan",
    "SimulateRequest",
    "Simulation",
    "Softening",
    "StageProgress",
    "StudyReport",
    "StudySpec",
    "StudyStatus",
    "StudySummary",
    "Unauthorized",
    "Unavailable",
    "UndefinedCandidate",
    "UniformBehavior",
    "UploadedPolicies",
    "UploadedPolicy",
    "plot",
]
