//! The one error type of dataset reading and validation.
//!
//! Every variant says *where* the problem is (episode index and id, step index, field; or a
//! line and column of a CSV file) so that the CLI can print a one-line message and the server
//! can fill its `{"error": {"code", "message", "field"}}` body from [`DatasetError::code`],
//! the `Display` text and [`DatasetError::field`].

/// Why a dataset was rejected, with the location of the first problem found.
///
/// Validation visits the dataset in a stable order (dataset-level facts, then episodes in
/// order, steps in order, and within a step `features`, `state`, `action`, `reward`), so the
/// same invalid input always reports the same error.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DatasetError {
    /// The bytes are not JSON of the expected shape (serde's message, 1-based line/column).
    #[error("invalid JSON at line {line}, column {column}: {message}")]
    Json {
        /// 1-based line of the problem.
        line: usize,
        /// 1-based column of the problem.
        column: usize,
        /// What serde found wrong.
        message: String,
    },
    /// Well-formed JSON of the wrong shape (a missing field, a negative action, an unknown
    /// enum value or field), located by its JSON path.
    #[error("{path}: {message}")]
    Shape {
        /// JSON path of the offending value, e.g. `episodes[0].steps[3].action`.
        path: String,
        /// What serde found wrong.
        message: String,
    },
    /// A size (`feature_dim`, `n_actions`, `n_states`) is above what this build accepts: the
    /// estimators allocate tables and networks by these sizes, so they are bounded here.
    #[error("{field} must be at most {max}, got {value}")]
    TooLarge {
        /// `feature_dim`, `n_actions` or `n_states`.
        field: &'static str,
        /// The declared size.
        value: u64,
        /// The bound.
        max: u64,
    },
    /// The file declares a format version this build does not read.
    #[error("unsupported schema_version {found}: this build reads version {supported}")]
    UnsupportedSchemaVersion {
        /// The version found in the input.
        found: u64,
        /// The version this build reads ([`super::SCHEMA_VERSION`]).
        supported: u32,
    },
    /// γ is NaN, infinite or outside `[0, 1]`.
    #[error("gamma must be a finite number in [0, 1], got {gamma}")]
    InvalidGamma {
        /// The rejected discount.
        gamma: f64,
    },
    /// `feature_dim` is 0: every method needs at least one feature.
    #[error("feature_dim must be at least 1")]
    ZeroFeatureDim,
    /// `n_actions` is 0: no step could have a valid action.
    #[error("n_actions must be at least 1")]
    ZeroActions,
    /// `n_states` is given as 0: no step could have a valid state.
    #[error("n_states must be at least 1 when given")]
    ZeroStates,
    /// The dataset has no episodes at all.
    #[error("the dataset has no episodes")]
    NoEpisodes,
    /// Two episodes share an id, which would make provenance and error messages ambiguous.
    #[error("episode {episode} (id {id}): duplicate id, already used by episode {first}")]
    DuplicateEpisodeId {
        /// Index of the second episode with this id.
        episode: usize,
        /// The repeated id.
        id: u64,
        /// Index of the first episode with this id.
        first: usize,
    },
    /// An episode without steps.
    #[error("episode {episode} (id {id}) has no steps")]
    EmptyEpisode {
        /// Index of the episode.
        episode: usize,
        /// Its id.
        id: u64,
    },
    /// A feature vector whose length differs from `feature_dim`.
    #[error(
        "episode {episode} (id {id}), step {step}: features has {found} values, \
         expected feature_dim = {expected}"
    )]
    FeatureLength {
        /// Index of the episode.
        episode: usize,
        /// Its id.
        id: u64,
        /// Index of the step in the episode.
        step: usize,
        /// `feature_dim`.
        expected: usize,
        /// The length found.
        found: usize,
    },
    /// A NaN or infinite feature value.
    #[error("episode {episode} (id {id}), step {step}: feature {index} is not finite ({value})")]
    NonFiniteFeature {
        /// Index of the episode.
        episode: usize,
        /// Its id.
        id: u64,
        /// Index of the step in the episode.
        step: usize,
        /// Index of the feature in the vector.
        index: usize,
        /// The rejected value.
        value: f32,
    },
    /// A step carries a discrete state but the dataset does not declare `n_states`.
    #[error(
        "episode {episode} (id {id}), step {step}: state {state} given but the dataset \
         declares no n_states"
    )]
    StateWithoutStateCount {
        /// Index of the episode.
        episode: usize,
        /// Its id.
        id: u64,
        /// Index of the step in the episode.
        step: usize,
        /// The state found.
        state: u32,
    },
    /// A discrete state index `>= n_states`.
    #[error(
        "episode {episode} (id {id}), step {step}: state {state} is out of range 0..{n_states}"
    )]
    StateOutOfRange {
        /// Index of the episode.
        episode: usize,
        /// Its id.
        id: u64,
        /// Index of the step in the episode.
        step: usize,
        /// The state found.
        state: u32,
        /// The declared number of states.
        n_states: usize,
    },
    /// An action index `>= n_actions`.
    #[error(
        "episode {episode} (id {id}), step {step}: action {action} is out of range 0..{n_actions}"
    )]
    ActionOutOfRange {
        /// Index of the episode.
        episode: usize,
        /// Its id.
        id: u64,
        /// Index of the step in the episode.
        step: usize,
        /// The action found.
        action: u32,
        /// The declared number of actions.
        n_actions: usize,
    },
    /// A step other than the last one has no action.
    #[error(
        "episode {episode} (id {id}), step {step}: no action, but only the last step of an \
         episode may lack one"
    )]
    MissingAction {
        /// Index of the episode.
        episode: usize,
        /// Its id.
        id: u64,
        /// Index of the step in the episode.
        step: usize,
    },
    /// A NaN or infinite reward.
    #[error("episode {episode} (id {id}), step {step}: reward is not finite ({value})")]
    NonFiniteReward {
        /// Index of the episode.
        episode: usize,
        /// Its id.
        id: u64,
        /// Index of the step in the episode.
        step: usize,
        /// The rejected value.
        value: f64,
    },
    /// The action-less final observation of a truncated episode has a nonzero reward: only a
    /// terminal exit step may carry a reward without an action.
    #[error(
        "episode {episode} (id {id}), step {step}: the action-less final step of a truncated \
         episode must have reward 0, got {reward}"
    )]
    TruncatedExitReward {
        /// Index of the episode.
        episode: usize,
        /// Its id.
        id: u64,
        /// Index of the step in the episode.
        step: usize,
        /// The rejected reward.
        reward: f64,
    },
    /// A logged behaviour probability that is not a probability of an action actually
    /// taken: NaN, infinite, ≤ 0 or > 1.
    #[error(
        "episode {episode} (id {id}), step {step}: logged propensity must be in (0, 1], \
         got {value}"
    )]
    InvalidPropensity {
        /// Index of the episode.
        episode: usize,
        /// Its id.
        id: u64,
        /// Index of the step in the episode.
        step: usize,
        /// The rejected value.
        value: f64,
    },
    /// A logged propensity on a step without an action (there is nothing it is the
    /// probability of).
    #[error(
        "episode {episode} (id {id}), step {step}: a logged propensity needs an action on the \
         same step"
    )]
    PropensityWithoutAction {
        /// Index of the episode.
        episode: usize,
        /// Its id.
        id: u64,
        /// Index of the step in the episode.
        step: usize,
    },
    /// A step with an action has no logged propensity, but the caller needs one on every
    /// such step (a study with `behavior: logged`).
    #[error(
        "episode {episode} (id {id}), step {step}: no logged propensity (logged behaviour \
         needs one on every step with an action)"
    )]
    MissingPropensity {
        /// Index of the episode.
        episode: usize,
        /// Its id.
        id: u64,
        /// Index of the step in the episode.
        step: usize,
    },
    /// `feature_names` is given but does not name every feature exactly once.
    #[error("feature_names: {message}")]
    FeatureNames {
        /// What is wrong.
        message: String,
    },
    /// A `.npz` file is malformed or its arrays do not fit together.
    #[error("{array}: {message}")]
    Npz {
        /// The array (or the archive) at fault, e.g. `observations.npy`.
        array: String,
        /// What is wrong.
        message: String,
    },
    /// A CSV file is malformed (header, field count, a value that does not parse, row order).
    #[error("line {line}{}: {message}", column_suffix(.column))]
    Csv {
        /// 1-based line of the problem.
        line: usize,
        /// Header name of the offending column, when one column is at fault.
        column: Option<String>,
        /// What is wrong.
        message: String,
    },
    /// A CSV file parsed, but the dataset it describes is invalid; `source` is the validation
    /// error and `line`/`column` the place in the file it comes from.
    #[error("line {line}, column {column}: {source}")]
    CsvRow {
        /// 1-based line of the offending row.
        line: usize,
        /// Header name of the offending column.
        column: String,
        /// The validation error, located in the dataset.
        source: Box<DatasetError>,
    },
    /// Reading the input failed (not a property of the data).
    #[error("read error at line {line}: {message}")]
    Io {
        /// 1-based line being read when the failure happened.
        line: usize,
        /// The I/O error's message.
        message: String,
    },
}

fn column_suffix(column: &Option<String>) -> String {
    match column {
        Some(name) => format!(", column {name}"),
        None => String::new(),
    }
}

/// Where in an episode a validation error points: used to build JSON paths and to map errors
/// back to CSV lines.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum StepField {
    /// The episode's `id`.
    Id,
    /// The episode's `steps` list itself.
    Steps,
    /// A step's whole `features` vector.
    Features,
    /// One feature value.
    Feature(usize),
    /// A step's `state`.
    State,
    /// A step's `action`.
    Action,
    /// A step's `reward`.
    Reward,
    /// A step's logged `propensity`.
    Propensity,
}

impl DatasetError {
    /// A stable machine-readable class of the error, for the API's `error.code`.
    pub fn code(&self) -> &'static str {
        match self {
            Self::Json { .. } => "invalid_json",
            Self::UnsupportedSchemaVersion { .. } => "unsupported_schema_version",
            Self::Csv { .. } => "invalid_csv",
            Self::Npz { .. } => "invalid_npz",
            Self::CsvRow { source, .. } => source.code(),
            Self::Io { .. } => "io_error",
            _ => "invalid_dataset",
        }
    }

    /// The location of the problem: a JSON path into the canonical format such as
    /// `episodes[3].steps[7].action`, or `line 17, column action` for CSV input; `None` when
    /// the problem has no narrower place than "the input" (a JSON syntax error carries its
    /// line and column in the message).
    pub fn field(&self) -> Option<String> {
        match self {
            Self::Json { .. } | Self::Io { .. } => None,
            Self::UnsupportedSchemaVersion { .. } => Some("schema_version".into()),
            Self::Shape { path, .. } => Some(path.clone()),
            Self::TooLarge { field, .. } => Some((*field).into()),
            Self::InvalidGamma { .. } => Some("gamma".into()),
            Self::ZeroFeatureDim => Some("feature_dim".into()),
            Self::ZeroActions => Some("n_actions".into()),
            Self::ZeroStates => Some("n_states".into()),
            Self::NoEpisodes => Some("episodes".into()),
            Self::FeatureNames { .. } => Some("feature_names".into()),
            Self::Npz { array, .. } => Some(array.clone()),
            Self::Csv { line, column, .. } => Some(format!("line {line}{}", column_suffix(column))),
            Self::CsvRow { line, column, .. } => Some(format!("line {line}, column {column}")),
            _ => {
                let (episode, step, field) = self.location()?;
                let mut path = format!("episodes[{episode}]");
                if let Some(step) = step {
                    path.push_str(&format!(".steps[{step}]"));
                }
                match field {
                    StepField::Id => path.push_str(".id"),
                    StepField::Steps => path.push_str(".steps"),
                    StepField::Features => path.push_str(".features"),
                    StepField::Feature(k) => path.push_str(&format!(".features[{k}]")),
                    StepField::State => path.push_str(".state"),
                    StepField::Action => path.push_str(".action"),
                    StepField::Reward => path.push_str(".reward"),
                    StepField::Propensity => path.push_str(".propensity"),
                }
                Some(path)
            }
        }
    }

    /// Episode index, step index (when the error is about a step) and field of an
    /// episode-level validation error; `None` for the other variants.
    pub(crate) fn location(&self) -> Option<(usize, Option<usize>, StepField)> {
        Some(match *self {
            Self::DuplicateEpisodeId { episode, .. } => (episode, None, StepField::Id),
            Self::EmptyEpisode { episode, .. } => (episode, None, StepField::Steps),
            Self::FeatureLength { episode, step, .. } => (episode, Some(step), StepField::Features),
            Self::NonFiniteFeature {
                episode,
                step,
                index,
                ..
            } => (episode, Some(step), StepField::Feature(index)),
            Self::StateWithoutStateCount { episode, step, .. }
            | Self::StateOutOfRange { episode, step, .. } => {
                (episode, Some(step), StepField::State)
            }
            Self::ActionOutOfRange { episode, step, .. }
            | Self::MissingAction { episode, step, .. } => (episode, Some(step), StepField::Action),
            Self::NonFiniteReward { episode, step, .. }
            | Self::TruncatedExitReward { episode, step, .. } => {
                (episode, Some(step), StepField::Reward)
            }
            Self::InvalidPropensity { episode, step, .. }
            | Self::PropensityWithoutAction { episode, step, .. }
            | Self::MissingPropensity { episode, step, .. } => {
                (episode, Some(step), StepField::Propensity)
            }
            _ => return None,
        })
    }
}
