//! The opesel coordinator: storage, the job state machine, the study planner and the REST API.
