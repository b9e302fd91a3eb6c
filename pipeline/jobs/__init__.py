"""Jobs: orchestration only: which stage runs on which recording, where its outputs go
(`catalog`), what is up to date, one `make` behind every stage; per session (`run`), per
study (`study`, on Dask), `study reproduce`. Holds no algorithm.
"""

from pipeline.jobs.calibrate import calibrate_camera
from pipeline.jobs.catalog import FIGURES_DIR, STUDY_REVIEW_FILE, review_path, review_sources
from pipeline.jobs.cluster import ClusterInfo, check_scheduler
from pipeline.jobs.correct import correct_session
from pipeline.jobs.design import run_design
from pipeline.jobs.init import init_study_folder
from pipeline.jobs.make import Context, Key, ProgressFactory, make, make_all
from pipeline.jobs.outcome import FAILED, Options, Outcome
from pipeline.jobs.plan import RECORDING_STAGES, STAGES
from pipeline.jobs.reproduce import load_published_study, locate_inputs, reproduce
from pipeline.jobs.review import review_command
from pipeline.jobs.run import (
    SessionRun,
    TruthComparison,
    compare_to_truth,
    prepare_session,
    read_truth,
    review_study_tables,
    run_session,
    session_transfer_config,
    study_review_files,
    study_toml_args,
    study_transfer_config,
)
from pipeline.jobs.session import detect_session, ingest_session, review_session, segment_session
from pipeline.jobs.status import StatusReport, read_status
from pipeline.jobs.study import StudyProgress, StudyRun, run_study

__all__ = ["FAILED", "FIGURES_DIR", "RECORDING_STAGES", "STAGES", "STUDY_REVIEW_FILE", "ClusterInfo",
           "Context", "Key", "Options", "Outcome", "ProgressFactory", "SessionRun", "StatusReport",
           "StudyProgress", "StudyRun", "TruthComparison", "calibrate_camera", "check_scheduler",
           "compare_to_truth", "correct_session", "detect_session", "ingest_session", "init_study_folder",
           "load_published_study", "locate_inputs", "make", "make_all", "prepare_session", "read_status",
           "read_truth", "reproduce", "review_command", "review_path", "review_session", "review_sources",
           "review_study_tables", "run_design", "run_session", "run_study", "segment_session",
           "session_transfer_config", "study_review_files", "study_toml_args", "study_transfer_config"]
