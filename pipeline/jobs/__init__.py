"""Jobs: orchestration only: which stage runs on which recording, where its outputs go, what
is up to date; per session, per study, `study reproduce`. Holds no algorithm.
"""

from pipeline.jobs.calibrate import calibrate_camera
from pipeline.jobs.correct import correct_session
from pipeline.jobs.design import run_design
from pipeline.jobs.init import init_study_folder
from pipeline.jobs.reproduce import load_published_study, locate_inputs, reproduce
from pipeline.jobs.review import review_command
from pipeline.jobs.run import (
    RunOptions,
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
from pipeline.jobs.session import (
    ProgressFactory,
    RecordingOutcome,
    detect_session,
    ingest_session,
    output_path,
    review_path,
    review_session,
    review_sources,
    segment_session,
)
from pipeline.jobs.study import (
    RECORDING_STAGES,
    STAGES,
    ClusterInfo,
    StatusReport,
    StudyOptions,
    StudyProgress,
    StudyRun,
    TaskRecord,
    check_scheduler,
    read_status,
    run_study,
)

__all__ = ["RECORDING_STAGES", "STAGES", "ClusterInfo", "ProgressFactory", "RecordingOutcome", "RunOptions",
           "SessionRun", "StatusReport", "StudyOptions", "StudyProgress", "StudyRun", "TaskRecord",
           "TruthComparison", "calibrate_camera", "check_scheduler", "compare_to_truth", "correct_session",
           "detect_session",
           "ingest_session", "init_study_folder", "load_published_study", "locate_inputs", "output_path",
           "prepare_session", "read_status", "read_truth", "reproduce", "review_command", "review_path",
           "review_session", "review_sources",
           "review_study_tables", "run_design", "run_session", "run_study", "segment_session",
           "session_transfer_config", "study_review_files", "study_toml_args", "study_transfer_config"]
