//! CSV import and export: one row per step, for data that comes from spreadsheets, pandas or
//! the reference study's `*-features.csv` files.
//!
//! # Format
//!
//! A header row names the columns, in any order:
//! - `episode`: the episode id (a non-negative integer);
//! - `step`: the step index, 0, 1, 2, … within the episode;
//! - `action`: the action index, or empty for an action-less final step;
//! - `reward`: the reward of the step;
//! - `f0`, `f1`, …, `f{d-1}`: the features; `feature_dim` is the number of these columns;
//! - `state` (optional): the discrete state index, or empty;
//! - `end` (optional): `terminated` or `truncated`, only on an episode's last row. When absent
//!   or empty the episode is `terminated` if its last step has no action, else `truncated`;
//! - `propensity` (optional): the logged behaviour policy's probability of the step's action,
//!   in `(0, 1]`, or empty.
//!
//! Exports with other column names are read through a [`CsvColumns`] mapping
//! ([`Dataset::from_csv_reader_mapped`]).
//!
//! The rows of an episode are contiguous and in step order. Fields may be quoted (RFC 4180,
//! without line breaks inside a field); spaces around unquoted fields and blank lines are
//! ignored. `n_actions`, `gamma` and `n_states` are not in the file: they come with
//! [`CsvOptions`].
//!
//! Errors carry the 1-based line number and the column name. A file that parses but describes
//! an invalid dataset gets [`DatasetError::CsvRow`]: the validation error plus the line and
//! column it comes from.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::io::{BufRead, BufReader, Read, Write};
use std::ops::Range;
use std::str::FromStr;

use super::csv_columns::CsvColumns;
use super::error::StepField;
use super::validate::validate_facts;
use super::{Dataset, DatasetError, Episode, EpisodeEnd, Step, SCHEMA_VERSION};

/// The dataset facts a CSV file does not carry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CsvOptions {
    /// Actions are integers in `0..n_actions`.
    pub n_actions: usize,
    /// Discount factor γ in `[0, 1]`.
    pub gamma: f64,
    /// Number of discrete states, required when the file has a non-empty `state` column.
    pub n_states: Option<usize>,
}

/// Where each kind of column sits in a row.
pub(super) struct Header {
    pub(super) names: Vec<String>,
    pub(super) episode: usize,
    pub(super) step: usize,
    pub(super) action: usize,
    pub(super) reward: usize,
    /// Position of feature `k` at index `k`.
    pub(super) features: Vec<usize>,
    pub(super) state: Option<usize>,
    pub(super) end: Option<usize>,
    pub(super) propensity: Option<usize>,
    /// The features' names to keep in the dataset (empty for the native `f0, f1, …`).
    pub(super) feature_names: Vec<String>,
    /// Native files number steps 0, 1, 2, …; mapped exports only need them increasing (a
    /// `bloc` column may start at 1 or skip a value).
    pub(super) exact_steps: bool,
}

pub(super) fn csv_error(
    line: usize,
    column: Option<&str>,
    message: impl Into<String>,
) -> DatasetError {
    DatasetError::Csv {
        line,
        column: column.map(str::to_owned),
        message: message.into(),
    }
}

impl Header {
    fn parse(line_no: usize, fields: &[&str]) -> Result<Header, DatasetError> {
        let mut episode = None;
        let mut step = None;
        let mut action = None;
        let mut reward = None;
        let mut state = None;
        let mut end = None;
        let mut propensity = None;
        let mut features: Vec<Option<usize>> = Vec::new();
        for (pos, &name) in fields.iter().enumerate() {
            let slot =
                match name {
                    "episode" => &mut episode,
                    "step" => &mut step,
                    "action" => &mut action,
                    "reward" => &mut reward,
                    "state" => &mut state,
                    "end" => &mut end,
                    "propensity" => &mut propensity,
                    _ => match feature_index(name) {
                        // Every f_j with j <= k must be a column too, so k is below the
                        // column count; checking that first also bounds the table below.
                        Some(k) if k >= fields.len() => {
                            return Err(csv_error(
                                line_no,
                                Some(name),
                                format!(
                                    "feature column {name} needs f0..f{} too, but the header \
                                     has only {} columns",
                                    k - 1,
                                    fields.len()
                                ),
                            ))
                        }
                        Some(k) => {
                            if features.len() <= k {
                                features.resize(k + 1, None);
                            }
                            &mut features[k]
                        }
                        None => return Err(csv_error(
                            line_no,
                            Some(name),
                            "unknown column (expected episode, step, action, reward, f0, f1, …, \
                             and optionally state, end, propensity; pass a column mapping to \
                             read other names)",
                        )),
                    },
                };
            if slot.replace(pos).is_some() {
                return Err(csv_error(line_no, Some(name), "duplicate column"));
            }
        }
        let required = |slot: Option<usize>, name: &str| {
            slot.ok_or_else(|| csv_error(line_no, Some(name), "missing required column"))
        };
        let episode = required(episode, "episode")?;
        let step = required(step, "step")?;
        let action = required(action, "action")?;
        let reward = required(reward, "reward")?;
        if features.is_empty() {
            return Err(csv_error(line_no, None, "no feature columns f0, f1, …"));
        }
        let features = features
            .iter()
            .enumerate()
            .map(|(k, pos)| {
                pos.ok_or_else(|| {
                    csv_error(
                        line_no,
                        Some(&format!("f{k}")),
                        format!(
                            "missing feature column: with f{} present, f0..f{} must all be present",
                            features.len() - 1,
                            features.len() - 1
                        ),
                    )
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Header {
            names: fields.iter().map(|s| (*s).to_owned()).collect(),
            episode,
            step,
            action,
            reward,
            features,
            state,
            end,
            propensity,
            feature_names: Vec::new(),
            exact_steps: true,
        })
    }
}

/// `fK` with K a decimal number without leading zeros.
fn feature_index(name: &str) -> Option<usize> {
    let digits = name.strip_prefix('f')?;
    if digits.is_empty()
        || !digits.bytes().all(|b| b.is_ascii_digit())
        || (digits.len() > 1 && digits.starts_with('0'))
    {
        return None;
    }
    digits.parse().ok()
}

/// Splits one line into fields. Unquoted fields are trimmed of spaces and tabs; quoted fields
/// keep their content with `""` read as `"`. Field texts are ranges into `line` when the line
/// has no quotes, else into `scratch` (returned as the text to index).
fn split_fields<'a>(
    line: &'a str,
    ranges: &mut Vec<Range<usize>>,
    scratch: &'a mut String,
) -> Result<&'a str, &'static str> {
    ranges.clear();
    if !line.contains('"') {
        let mut start = 0;
        for piece in line.split(',') {
            let trimmed = piece.trim_matches([' ', '\t']);
            let offset = start + (piece.len() - piece.trim_start_matches([' ', '\t']).len());
            ranges.push(offset..offset + trimmed.len());
            start += piece.len() + 1;
        }
        return Ok(line);
    }
    scratch.clear();
    let mut chars = line.chars().peekable();
    loop {
        // Start of a field: skip leading blanks.
        while matches!(chars.peek(), Some(' ' | '\t')) {
            chars.next();
        }
        let begin = scratch.len();
        if chars.peek() == Some(&'"') {
            chars.next();
            loop {
                match chars.next() {
                    None => return Err("unterminated quoted field"),
                    Some('"') if chars.peek() == Some(&'"') => {
                        chars.next();
                        scratch.push('"');
                    }
                    Some('"') => break,
                    Some(c) => scratch.push(c),
                }
            }
            ranges.push(begin..scratch.len());
            while matches!(chars.peek(), Some(' ' | '\t')) {
                chars.next();
            }
            match chars.next() {
                None => return Ok(scratch),
                Some(',') => continue,
                Some(_) => return Err("unexpected text after a closing quote"),
            }
        }
        loop {
            match chars.next() {
                None => {
                    let text = scratch[begin..].trim_end_matches([' ', '\t']).len();
                    ranges.push(begin..begin + text);
                    return Ok(scratch);
                }
                Some(',') => {
                    let text = scratch[begin..].trim_end_matches([' ', '\t']).len();
                    ranges.push(begin..begin + text);
                    break;
                }
                Some('"') => return Err("a quote inside an unquoted field"),
                Some(c) => scratch.push(c),
            }
        }
    }
}

/// Parses a non-negative integer field with a message that says what is wrong.
fn parse_index<T: FromStr>(text: &str) -> Result<T, String> {
    if let Ok(v) = text.parse::<T>() {
        return Ok(v);
    }
    if text.is_empty() {
        return Err("empty, expected a non-negative integer".into());
    }
    match text.parse::<i128>() {
        Ok(v) if v < 0 => Err(format!("{text:?} is negative")),
        Ok(_) => Err(format!("{text:?} is too large")),
        Err(_) => Err(format!("{text:?} is not an integer")),
    }
}

fn parse_number<T: FromStr>(text: &str) -> Result<T, String> {
    text.parse::<T>()
        .map_err(|_| format!("{text:?} is not a number"))
}

/// The episodes read so far plus what is needed to point validation errors back at lines.
struct Builder {
    episodes: Vec<Episode>,
    /// Line of every step, in dataset order.
    step_lines: Vec<usize>,
    /// Index into `step_lines` of each episode's first step.
    episode_offsets: Vec<usize>,
    /// First line of each episode id, to reject non-contiguous rows.
    first_line: HashMap<u64, usize>,
    /// `end` given on the current episode's latest row, with its line.
    pending_end: Option<(EpisodeEnd, usize)>,
    /// The `step` value of the latest row.
    last_step: u64,
    /// See [`Builder::close_episode`].
    exit_after_terminal: bool,
}

impl Builder {
    /// Settles the current episode's end: the explicit flag, else the default rule.
    ///
    /// With `exit_after_terminal` (mapped exports, whose rows all carry actions), an episode
    /// flagged terminated on a row with an action gets an action-less exit step after it
    /// (reward 0, the last features repeated, never bootstrapped from), so that its last
    /// transition exists and ends the episode.
    fn close_episode(&mut self) {
        let pending = self.pending_end.take();
        if let Some(episode) = self.episodes.last_mut() {
            episode.end = match pending {
                Some((end, _)) => end,
                None if episode.steps.last().is_some_and(|s| s.action.is_none()) => {
                    EpisodeEnd::Terminated
                }
                None => EpisodeEnd::Truncated,
            };
            if self.exit_after_terminal && episode.end == EpisodeEnd::Terminated {
                if let Some(last) = episode.steps.last().filter(|s| s.action.is_some()) {
                    let exit = Step {
                        features: last.features.clone(),
                        state: last.state,
                        action: None,
                        reward: 0.0,
                        propensity: None,
                    };
                    episode.steps.push(exit);
                    let line = self.step_lines.last().copied().unwrap_or(0);
                    self.step_lines.push(line);
                }
            }
        }
    }
}

impl Dataset {
    /// Imports a dataset from CSV (see the module docs for the format) and validates it.
    pub fn from_csv_reader<R: Read>(
        reader: R,
        options: CsvOptions,
    ) -> Result<Dataset, DatasetError> {
        read_csv(reader, options, None)
    }

    /// Imports a CSV export whose columns are named by `columns` (see [`CsvColumns`]): other
    /// names, feature columns by list or prefix, unmapped columns ignored.
    pub fn from_csv_reader_mapped<R: Read>(
        reader: R,
        options: CsvOptions,
        columns: &CsvColumns,
    ) -> Result<Dataset, DatasetError> {
        read_csv(reader, options, Some(columns))
    }
}

fn read_csv<R: Read>(
    reader: R,
    options: CsvOptions,
    columns: Option<&CsvColumns>,
) -> Result<Dataset, DatasetError> {
    {
        let mut reader = BufReader::new(reader);
        let mut raw = Vec::new();
        let mut line_no = 0usize;
        let mut ranges = Vec::new();
        let mut scratch = String::new();

        // Reads the next non-blank line into `raw`; false at end of input.
        let mut next_line =
            |raw: &mut Vec<u8>, line_no: &mut usize| -> Result<bool, DatasetError> {
                loop {
                    raw.clear();
                    let n = reader
                        .read_until(b'\n', raw)
                        .map_err(|e| DatasetError::Io {
                            line: *line_no + 1,
                            message: e.to_string(),
                        })?;
                    if n == 0 {
                        return Ok(false);
                    }
                    *line_no += 1;
                    while matches!(raw.last(), Some(b'\n' | b'\r')) {
                        raw.pop();
                    }
                    if *line_no == 1 && raw.starts_with(b"\xEF\xBB\xBF") {
                        raw.drain(..3);
                    }
                    if !raw.iter().all(|b| matches!(b, b' ' | b'\t')) {
                        return Ok(true);
                    }
                }
            };
        let as_str = |raw: &[u8], line_no: usize| -> Result<String, DatasetError> {
            std::str::from_utf8(raw)
                .map(str::to_owned)
                .map_err(|_| csv_error(line_no, None, "not valid UTF-8"))
        };

        if !next_line(&mut raw, &mut line_no)? {
            return Err(csv_error(1, None, "empty input: a header row is required"));
        }
        let header_line = line_no;
        let header = {
            let text = as_str(&raw, line_no)?;
            let fields_text = split_fields(&text, &mut ranges, &mut scratch)
                .map_err(|m| csv_error(header_line, None, m))?;
            let names: Vec<&str> = ranges.iter().map(|r| &fields_text[r.clone()]).collect();
            match columns {
                None => Header::parse(header_line, &names)?,
                Some(columns) => columns.header(header_line, &names)?,
            }
        };
        let d = header.features.len();
        validate_facts(options.gamma, d, options.n_actions, options.n_states)?;
        let n_columns = header.names.len();

        let mut b = Builder {
            episodes: Vec::new(),
            step_lines: Vec::new(),
            episode_offsets: Vec::new(),
            first_line: HashMap::new(),
            pending_end: None,
            last_step: 0,
            exit_after_terminal: !header.exact_steps,
        };
        while next_line(&mut raw, &mut line_no)? {
            let line = line_no;
            let text =
                std::str::from_utf8(&raw).map_err(|_| csv_error(line, None, "not valid UTF-8"))?;
            let fields_text = split_fields(text, &mut ranges, &mut scratch)
                .map_err(|m| csv_error(line, None, m))?;
            if ranges.len() != n_columns {
                return Err(csv_error(
                    line,
                    None,
                    format!("expected {n_columns} fields, found {}", ranges.len()),
                ));
            }
            let field = |pos: usize| &fields_text[ranges[pos].clone()];
            let fail =
                |pos: usize, message: String| csv_error(line, Some(&header.names[pos]), message);

            let id: u64 =
                parse_index(field(header.episode)).map_err(|m| fail(header.episode, m))?;
            let step: u64 = parse_index(field(header.step)).map_err(|m| fail(header.step, m))?;
            let continues = b.episodes.last().is_some_and(|ep| ep.id == id);
            if continues && !header.exact_steps && step <= b.last_step {
                return Err(fail(
                    header.step,
                    format!(
                        "episode {id} has step {step} after step {}: steps must increase \
                         within an episode",
                        b.last_step
                    ),
                ));
            }
            if continues {
                let expected = b.episodes.last().map_or(0, |ep| ep.steps.len()) as u64;
                if header.exact_steps && step != expected {
                    return Err(fail(
                        header.step,
                        format!(
                            "episode {id} has step {step} after step {}: steps must be 0, 1, 2, … in order",
                            expected - 1
                        ),
                    ));
                }
                if let Some((_, end_line)) = b.pending_end {
                    let pos = header.end.unwrap_or(header.step);
                    return Err(csv_error(
                        end_line,
                        Some(&header.names[pos]),
                        format!("end is given on a row that is not the last of episode {id}"),
                    ));
                }
            } else {
                b.close_episode();
                if let Some(&first) = b.first_line.get(&id) {
                    return Err(fail(
                        header.episode,
                        format!(
                            "episode {id} appears again: the rows of an episode must be contiguous \
                             (it started on line {first})"
                        ),
                    ));
                }
                if header.exact_steps && step != 0 {
                    return Err(fail(
                        header.step,
                        format!("episode {id} starts at step {step}: steps must start at 0"),
                    ));
                }
                b.first_line.insert(id, line);
                b.episode_offsets.push(b.step_lines.len());
                b.episodes.push(Episode {
                    id,
                    end: EpisodeEnd::Truncated,
                    steps: Vec::new(),
                });
            }

            let action = match field(header.action) {
                "" => None,
                text => Some(parse_index::<u32>(text).map_err(|m| fail(header.action, m))?),
            };
            let reward: f64 =
                parse_number(field(header.reward)).map_err(|m| fail(header.reward, m))?;
            let mut features = Vec::with_capacity(d);
            for &pos in &header.features {
                features.push(parse_number::<f32>(field(pos)).map_err(|m| fail(pos, m))?);
            }
            let state = match header.state.map(field) {
                None | Some("") => None,
                Some(text) => {
                    let pos = header.state.unwrap_or(0);
                    Some(parse_index::<u32>(text).map_err(|m| fail(pos, m))?)
                }
            };
            let propensity = match header.propensity.map(|pos| (pos, field(pos))) {
                None | Some((_, "")) => None,
                Some((pos, text)) => Some(parse_number::<f64>(text).map_err(|m| fail(pos, m))?),
            };
            if let Some(pos) = header.end {
                b.pending_end = match field(pos) {
                    "" => None,
                    "terminated" => Some((EpisodeEnd::Terminated, line)),
                    "truncated" => Some((EpisodeEnd::Truncated, line)),
                    // A done flag (0/1, true/false) as mapped exports write it.
                    "1" | "true" | "True" | "TRUE" if !header.exact_steps => {
                        Some((EpisodeEnd::Terminated, line))
                    }
                    "0" | "false" | "False" | "FALSE" if !header.exact_steps => None,
                    other => {
                        return Err(fail(
                            pos,
                            if header.exact_steps {
                                format!("{other:?} is not \"terminated\" or \"truncated\"")
                            } else {
                                format!(
                                    "{other:?} is not \"terminated\", \"truncated\" or a done \
                                     flag (1/0, true/false)"
                                )
                            },
                        ))
                    }
                };
            }
            b.last_step = step;
            b.step_lines.push(line);
            if let Some(episode) = b.episodes.last_mut() {
                episode.steps.push(Step {
                    features,
                    state,
                    action,
                    reward,
                    propensity,
                });
            }
        }
        b.close_episode();

        let dataset = Dataset {
            schema_version: SCHEMA_VERSION,
            feature_dim: d,
            n_actions: options.n_actions,
            gamma: options.gamma,
            n_states: options.n_states,
            episodes: b.episodes,
            feature_names: header.feature_names.clone(),
        };
        if let Err(err) = dataset.validate() {
            let Some((episode, step, field)) = err.location() else {
                return Err(err);
            };
            let index = b.episode_offsets.get(episode).copied().unwrap_or(0) + step.unwrap_or(0);
            let line = b.step_lines.get(index).copied().unwrap_or(header_line);
            let pos = match field {
                StepField::Id => header.episode,
                StepField::Steps => header.step,
                StepField::Features => header.features[0],
                StepField::Feature(k) => header
                    .features
                    .get(k)
                    .copied()
                    .unwrap_or(header.features[0]),
                StepField::State => header.state.unwrap_or(header.step),
                StepField::Action => header.action,
                StepField::Reward => header.reward,
                StepField::Propensity => header.propensity.unwrap_or(header.action),
            };
            return Err(DatasetError::CsvRow {
                line,
                column: header.names[pos].clone(),
                source: Box::new(err),
            });
        }
        Ok(dataset)
    }
}

impl Dataset {
    /// Writes the dataset as CSV in the format [`Dataset::from_csv_reader`] reads, with an
    /// explicit `end` on every episode's last row and a `state` column when any step has one.
    /// Numbers are written in their shortest exact form, so the file reads back bit for bit.
    pub fn write_csv<W: Write>(&self, writer: W) -> std::io::Result<()> {
        let mut out = std::io::BufWriter::new(writer);
        let with_state = self
            .episodes
            .iter()
            .any(|e| e.steps.iter().any(|s| s.state.is_some()));
        let mut row = String::with_capacity(64 + 16 * self.feature_dim);
        row.push_str("episode,step,action,reward");
        for k in 0..self.feature_dim {
            let _ = write!(row, ",f{k}");
        }
        if with_state {
            row.push_str(",state");
        }
        let with_propensity = self
            .episodes
            .iter()
            .any(|e| e.steps.iter().any(|s| s.propensity.is_some()));
        if with_propensity {
            row.push_str(",propensity");
        }
        row.push_str(",end\n");
        out.write_all(row.as_bytes())?;
        for episode in &self.episodes {
            let last = episode.steps.len().saturating_sub(1);
            for (t, step) in episode.steps.iter().enumerate() {
                row.clear();
                // Writing into a String cannot fail.
                let _ = write!(row, "{},{t},", episode.id);
                if let Some(a) = step.action {
                    let _ = write!(row, "{a}");
                }
                let _ = write!(row, ",{}", step.reward);
                for v in &step.features {
                    let _ = write!(row, ",{v}");
                }
                if with_state {
                    row.push(',');
                    if let Some(s) = step.state {
                        let _ = write!(row, "{s}");
                    }
                }
                if with_propensity {
                    row.push(',');
                    if let Some(p) = step.propensity {
                        let _ = write!(row, "{p}");
                    }
                }
                row.push(',');
                if t == last {
                    row.push_str(match episode.end {
                        EpisodeEnd::Terminated => "terminated",
                        EpisodeEnd::Truncated => "truncated",
                    });
                }
                row.push('\n');
                out.write_all(row.as_bytes())?;
            }
        }
        out.flush()
    }

    /// The CSV form of the dataset in memory (see [`Dataset::write_csv`]).
    pub fn to_csv_vec(&self) -> Vec<u8> {
        let mut buf = Vec::new();
        // Writing into a Vec cannot fail.
        let _ = self.write_csv(&mut buf);
        buf
    }
}

#[cfg(test)]
mod tests {
    use super::super::testutil::{assert_bit_identical, random_dataset};
    use super::*;

    const OPTIONS: CsvOptions = CsvOptions {
        n_actions: 3,
        gamma: 0.9,
        n_states: None,
    };

    fn read(text: &str) -> Result<Dataset, DatasetError> {
        Dataset::from_csv_reader(text.as_bytes(), OPTIONS)
    }

    fn read_err(text: &str) -> DatasetError {
        read(text).expect_err("input must be rejected")
    }

    /// The line, column and message of a CSV syntax error.
    fn csv_err(text: &str) -> (usize, Option<String>, String) {
        match read_err(text) {
            DatasetError::Csv {
                line,
                column,
                message,
            } => (line, column, message),
            other => panic!("expected a CSV error, got {other:?}"),
        }
    }

    /// The line, column and validation error of a CSV row error.
    fn row_err(text: &str) -> (usize, String, DatasetError) {
        match read_err(text) {
            DatasetError::CsvRow {
                line,
                column,
                source,
            } => (line, column, *source),
            other => panic!("expected a CSV row error, got {other:?}"),
        }
    }

    #[test]
    fn reads_columns_by_name_with_defaults_for_end() {
        let text = "\u{feff}f1,reward,episode,step,action,f0\r\n\
                    1.5,0,7,0,2,-0.25\r\n\
                    2,0.5,7,1,0,0\r\n\
                    3,-1,7,2,,1\r\n\
                    \r\n\
                    4,0,8,0,1,\"2.5\"\r\n\
                    5,0, 8 ,1,1,3\r\n";
        let d = read(text).unwrap();
        assert_eq!(d.feature_dim, 2);
        assert_eq!(d.n_actions, 3);
        assert_eq!(d.gamma, 0.9);
        assert_eq!(d.episodes.len(), 2);
        let e = &d.episodes[0];
        assert_eq!((e.id, e.end, e.steps.len()), (7, EpisodeEnd::Terminated, 3));
        assert_eq!(e.steps[0].features, vec![-0.25, 1.5]);
        assert_eq!(e.steps[0].action, Some(2));
        assert_eq!(e.steps[2].action, None);
        assert_eq!(e.steps[2].reward, -1.0);
        let e = &d.episodes[1];
        assert_eq!((e.id, e.end, e.steps.len()), (8, EpisodeEnd::Truncated, 2));
        assert_eq!(e.steps[0].features, vec![2.5, 4.0]);
        assert_eq!(e.steps[1].features, vec![3.0, 5.0]);
    }

    #[test]
    fn explicit_end_and_state_columns() {
        let text = "episode,step,action,reward,f0,state,end\n\
                    1,0,0,0,0.5,3,\n\
                    1,1,1,0,0.25,2,terminated\n\
                    2,0,1,0,1,,\n\
                    2,1,,0,1,0,truncated\n";
        let d = Dataset::from_csv_reader(
            text.as_bytes(),
            CsvOptions {
                n_states: Some(4),
                ..OPTIONS
            },
        )
        .unwrap();
        assert_eq!(d.n_states, Some(4));
        assert_eq!(d.episodes[0].end, EpisodeEnd::Terminated);
        assert_eq!(d.episodes[0].steps[0].state, Some(3));
        assert_eq!(d.episodes[1].end, EpisodeEnd::Truncated);
        assert_eq!(d.episodes[1].steps[0].state, None);
        assert_eq!(d.episodes[1].steps[1].action, None);
    }

    #[test]
    fn csv_round_trip_is_bit_exact() {
        let original = random_dataset(11, 2_000);
        let bytes = original.to_csv_vec();
        let options = CsvOptions {
            n_actions: original.n_actions,
            gamma: original.gamma,
            n_states: original.n_states,
        };
        let back = Dataset::from_csv_reader(bytes.as_slice(), options).unwrap();
        assert_bit_identical(&original, &back);
        assert_eq!(back, original);
        assert_eq!(back.to_csv_vec(), bytes);
        // And CSV → JSON → CSV changes nothing either.
        let via_json = Dataset::from_json_slice(&back.to_json_vec()).unwrap();
        assert_eq!(via_json.to_csv_vec(), bytes);
    }

    #[test]
    fn header_errors() {
        assert_eq!(
            csv_err(""),
            (1, None, "empty input: a header row is required".into())
        );
        let (line, column, message) = csv_err("episode,step,action,reward,f0,colour\n");
        assert_eq!((line, column.as_deref()), (1, Some("colour")));
        assert!(message.starts_with("unknown column"), "{message}");
        let (line, column, message) = csv_err("episode,step,action,reward,f0,step\n");
        assert_eq!(
            (line, column.as_deref(), message.as_str()),
            (1, Some("step"), "duplicate column")
        );
        let (_, column, message) = csv_err("episode,step,reward,f0\n1,0,0,0\n");
        assert_eq!(
            (column.as_deref(), message.as_str()),
            (Some("action"), "missing required column")
        );
        let (_, column, message) = csv_err("episode,step,action,reward\n1,0,0,0\n");
        assert_eq!(
            (column, message.as_str()),
            (None, "no feature columns f0, f1, …")
        );
        let (_, column, _) = csv_err("episode,step,action,reward,f0,f2\n");
        assert_eq!(column.as_deref(), Some("f1"));
        // A huge index is rejected without allocating a table for it.
        let (_, column, message) = csv_err("episode,step,action,reward,f0,f99999999999\n");
        assert_eq!(column.as_deref(), Some("f99999999999"));
        assert!(message.contains("only 6 columns"), "{message}");
        // "f01" is not a feature column name.
        let (_, column, _) = csv_err("episode,step,action,reward,f0,f01\n");
        assert_eq!(column.as_deref(), Some("f01"));
    }

    #[test]
    fn options_are_validated_before_rows() {
        let text = "episode,step,action,reward,f0\n1,0,x,0,0\n";
        let e = Dataset::from_csv_reader(
            text.as_bytes(),
            CsvOptions {
                gamma: 1.5,
                ..OPTIONS
            },
        )
        .unwrap_err();
        assert_eq!(e, DatasetError::InvalidGamma { gamma: 1.5 });
        let e = Dataset::from_csv_reader(
            text.as_bytes(),
            CsvOptions {
                n_actions: 0,
                ..OPTIONS
            },
        )
        .unwrap_err();
        assert_eq!(e, DatasetError::ZeroActions);
        // A header alone is a dataset without episodes.
        assert_eq!(
            read_err("episode,step,action,reward,f0\n"),
            DatasetError::NoEpisodes
        );
    }

    #[test]
    fn value_errors_name_line_and_column() {
        const H: &str = "episode,step,action,reward,f0,f1\n";
        let e = read_err(&format!("{H}1,0,0,0,0,0\n1,1,x,0,0,0\n"));
        assert_eq!(
            e.to_string(),
            "line 3, column action: \"x\" is not an integer"
        );
        assert_eq!(e.field().as_deref(), Some("line 3, column action"));
        assert_eq!(e.code(), "invalid_csv");
        assert_eq!(
            csv_err(&format!("{H}1,0,-1,0,0,0\n")),
            (2, Some("action".into()), "\"-1\" is negative".into())
        );
        assert_eq!(
            csv_err(&format!("{H}1,0,99999999999,0,0,0\n")),
            (
                2,
                Some("action".into()),
                "\"99999999999\" is too large".into()
            )
        );
        assert_eq!(
            csv_err(&format!("{H}1,0,0,zero,0,0\n")),
            (2, Some("reward".into()), "\"zero\" is not a number".into())
        );
        assert_eq!(
            csv_err(&format!("{H}1,0,0,0,0,\n")),
            (2, Some("f1".into()), "\"\" is not a number".into())
        );
        assert_eq!(
            csv_err(&format!("{H}x1,0,0,0,0,0\n")),
            (2, Some("episode".into()), "\"x1\" is not an integer".into())
        );
        assert_eq!(
            csv_err(&format!("{H}1,0,0,0,0\n")),
            (2, None, "expected 6 fields, found 5".into())
        );
        assert_eq!(
            csv_err(&format!("{H}1,0,0,0,\"0,0\n")),
            (2, None, "unterminated quoted field".into())
        );
        let text = "episode,step,action,reward,f0,end\n1,0,0,0,0,done\n";
        assert_eq!(
            csv_err(text),
            (
                2,
                Some("end".into()),
                "\"done\" is not \"terminated\" or \"truncated\"".into()
            )
        );
    }

    #[test]
    fn row_order_errors() {
        const H: &str = "episode,step,action,reward,f0\n";
        let (line, column, message) = csv_err(&format!("{H}1,0,0,0,0\n1,2,0,0,0\n"));
        assert_eq!((line, column.as_deref()), (3, Some("step")));
        assert!(message.contains("step 2 after step 0"), "{message}");
        let (line, column, message) = csv_err(&format!("{H}1,0,0,0,0\n2,1,0,0,0\n"));
        assert_eq!((line, column.as_deref()), (3, Some("step")));
        assert!(message.contains("must start at 0"), "{message}");
        let (line, column, message) = csv_err(&format!("{H}1,0,0,0,0\n2,0,0,0,0\n\n1,1,0,0,0\n"));
        assert_eq!((line, column.as_deref()), (5, Some("episode")));
        assert!(message.contains("started on line 2"), "{message}");
        let text = "episode,step,action,reward,f0,end\n1,0,0,0,0,truncated\n1,1,0,0,0,\n";
        let (line, column, message) = csv_err(text);
        assert_eq!((line, column.as_deref()), (2, Some("end")));
        assert!(message.contains("not the last"), "{message}");
    }

    #[test]
    fn validation_errors_point_at_the_row() {
        const H: &str = "episode,step,action,reward,f0,f1\n";
        let (line, column, source) =
            row_err(&format!("{H}1,0,0,0,0,0\n2,0,1,0,0,0\n2,1,3,0,0,0\n"));
        assert_eq!((line, column.as_str()), (4, "action"));
        assert_eq!(
            source,
            DatasetError::ActionOutOfRange {
                episode: 1,
                id: 2,
                step: 1,
                action: 3,
                n_actions: 3
            }
        );
        let e = read_err(&format!("{H}1,0,0,0,0,inf\n"));
        assert_eq!(e.field().as_deref(), Some("line 2, column f1"));
        assert_eq!(e.code(), "invalid_dataset");
        assert_eq!(
            e.to_string(),
            "line 2, column f1: episode 0 (id 1), step 0: feature 1 is not finite (inf)"
        );
        let (line, column, source) = row_err(&format!("{H}1,0,0,NaN,0,0\n"));
        assert_eq!((line, column.as_str()), (2, "reward"));
        assert!(matches!(source, DatasetError::NonFiniteReward { .. }));
        let (line, column, source) = row_err(&format!("{H}1,0,0,0,0,0\n1,1,,0,0,0\n1,2,1,0,0,0\n"));
        assert_eq!((line, column.as_str()), (3, "action"));
        assert!(matches!(
            source,
            DatasetError::MissingAction { step: 1, .. }
        ));
        let text = "episode,step,action,reward,f0,end\n1,0,0,0,0,\n1,1,,1,0,truncated\n";
        let (line, column, source) = row_err(text);
        assert_eq!((line, column.as_str()), (3, "reward"));
        assert!(matches!(source, DatasetError::TruncatedExitReward { .. }));
        let text = "episode,step,action,reward,f0,state\n1,0,0,0,0,\n1,1,0,0,0,2\n";
        let (line, column, source) = row_err(text);
        assert_eq!((line, column.as_str()), (3, "state"));
        assert!(matches!(
            source,
            DatasetError::StateWithoutStateCount { .. }
        ));
        let e = Dataset::from_csv_reader(
            text.as_bytes(),
            CsvOptions {
                n_states: Some(2),
                ..OPTIONS
            },
        )
        .unwrap_err();
        assert_eq!(e.field().as_deref(), Some("line 3, column state"));
    }
}
