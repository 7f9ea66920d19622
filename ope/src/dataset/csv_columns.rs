//! Column mappings for CSV exports that were not written for opesel: a cohort export names its
//! columns `icustay_id`, `bloc`, `iv_fluid_x_vaso`, … and carries columns no estimator reads.
//! A [`CsvColumns`] says which column plays which role; everything it does not name is ignored.
//!
//! Mapped files differ from the native format in three ways only: names come from the mapping
//! (each defaults to its native name), the step column only has to increase within an episode
//! (a `bloc` column may start at 1), and the end column may also hold a done flag (`1`/`true`
//! ends the episode as terminated, `0`/`false` says nothing). Since every row of an export
//! carries an action, an episode that ends terminated on such a row gets an action-less exit
//! step after it (reward 0, the last features repeated), so its last transition exists and is
//! `done`; the last row of a truncated episode has no recorded successor and gives no
//! transition.

use super::csv::{csv_error, Header};
use super::validate::check_feature_names;
use super::DatasetError;

/// Which columns hold the features.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FeatureColumns {
    /// These columns, in this order.
    List(Vec<String>),
    /// Every column whose name starts with this prefix (and plays no other role), in file
    /// order.
    Prefix(String),
}

/// The role of each column of a CSV export. Role names default to the native ones
/// (`episode`, `step`, `action`, `reward`); the optional roles are used when named (and then
/// required) or, unnamed, when a column of the native name is present.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CsvColumns {
    /// Episode id column (non-negative integers).
    pub episode: Option<String>,
    /// Step column (non-negative integers, increasing within an episode).
    pub step: Option<String>,
    /// Action column.
    pub action: Option<String>,
    /// Reward column.
    pub reward: Option<String>,
    /// Logged behaviour probability of the step's action.
    pub propensity: Option<String>,
    /// End-of-episode column: `terminated`, `truncated` or a done flag, on last rows.
    pub end: Option<String>,
    /// Discrete state index column.
    pub state: Option<String>,
    /// The feature columns.
    pub features: FeatureColumns,
}

impl CsvColumns {
    /// A mapping with every role at its native name and the features given by `features`.
    pub fn new(features: FeatureColumns) -> Self {
        CsvColumns {
            episode: None,
            step: None,
            action: None,
            reward: None,
            propensity: None,
            end: None,
            state: None,
            features,
        }
    }

    /// Locates every role in the header row `fields` (line `line_no`).
    pub(super) fn header(&self, line_no: usize, fields: &[&str]) -> Result<Header, DatasetError> {
        let position = |name: &str| -> Result<Option<usize>, DatasetError> {
            let mut found = fields.iter().enumerate().filter(|(_, f)| **f == name);
            let first = found.next().map(|(pos, _)| pos);
            if found.next().is_some() {
                return Err(csv_error(line_no, Some(name), "duplicate column"));
            }
            Ok(first)
        };
        let required = |role: &str, given: &Option<String>| -> Result<usize, DatasetError> {
            let name = given.as_deref().unwrap_or(role);
            position(name)?.ok_or_else(|| {
                csv_error(
                    line_no,
                    Some(name),
                    format!(
                        "missing column for the {role} (header: {})",
                        fields.join(",")
                    ),
                )
            })
        };
        let optional =
            |role: &str, given: &Option<String>| -> Result<Option<usize>, DatasetError> {
                match given {
                    Some(name) => position(name)?.map(Some).ok_or_else(|| {
                        csv_error(
                            line_no,
                            Some(name),
                            format!("missing column for the {role}"),
                        )
                    }),
                    None => position(role),
                }
            };
        let episode = required("episode", &self.episode)?;
        let step = required("step", &self.step)?;
        let action = required("action", &self.action)?;
        let reward = required("reward", &self.reward)?;
        let propensity = optional("propensity", &self.propensity)?;
        let end = optional("end", &self.end)?;
        let state = optional("state", &self.state)?;
        let roles: Vec<usize> = [Some(episode), Some(step), Some(action), Some(reward)]
            .into_iter()
            .chain([propensity, end, state])
            .flatten()
            .collect();
        for (i, a) in roles.iter().enumerate() {
            if roles[..i].contains(a) {
                return Err(csv_error(
                    line_no,
                    Some(fields[*a]),
                    "one column is mapped to two roles",
                ));
            }
        }
        let features: Vec<usize> = match &self.features {
            FeatureColumns::List(names) => {
                let mut positions = Vec::with_capacity(names.len());
                for name in names {
                    let pos = position(name)?
                        .ok_or_else(|| csv_error(line_no, Some(name), "missing feature column"))?;
                    if roles.contains(&pos) {
                        return Err(csv_error(
                            line_no,
                            Some(name),
                            "a feature column is also mapped to another role",
                        ));
                    }
                    positions.push(pos);
                }
                positions
            }
            FeatureColumns::Prefix(prefix) => (0..fields.len())
                .filter(|pos| fields[*pos].starts_with(prefix.as_str()) && !roles.contains(pos))
                .collect(),
        };
        if features.is_empty() {
            return Err(csv_error(
                line_no,
                None,
                match &self.features {
                    FeatureColumns::List(_) => "no feature columns listed".to_owned(),
                    FeatureColumns::Prefix(p) => format!("no column name starts with {p:?}"),
                },
            ));
        }
        let feature_names: Vec<String> =
            features.iter().map(|&pos| fields[pos].to_owned()).collect();
        check_feature_names(&feature_names, feature_names.len())
            .map_err(|e| csv_error(line_no, None, e.to_string()))?;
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
            feature_names,
            exact_steps: false,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::{CsvOptions, Dataset, EpisodeEnd};
    use super::*;

    const OPTIONS: CsvOptions = CsvOptions {
        n_actions: 25,
        gamma: 0.99,
        n_states: None,
    };

    /// A MIMIC-style export: other names, a `bloc` from 1, metadata columns, a done flag.
    const EXPORT: &str =
        "icustay_id,bloc,charttime,HR,SysBP,gender,iv_x_vaso,cum_reward,prob,died\n\
        200003,1,7245486000,98,110.5,1,4,0,0.25,0\n\
        200003,2,7245500400,102,105,1,12,0,0.5,0\n\
        200003,4,7245514800,95,99.25,1,0,-15,1,1\n\
        200011,1,6898925400,77,140,0,24,0,0.125,\n\
        200011,2,6898939800,80,135,0,24,15,0.75,\n";

    fn mapping(features: FeatureColumns) -> CsvColumns {
        CsvColumns {
            episode: Some("icustay_id".into()),
            step: Some("bloc".into()),
            action: Some("iv_x_vaso".into()),
            reward: Some("cum_reward".into()),
            propensity: Some("prob".into()),
            end: Some("died".into()),
            state: None,
            features,
        }
    }

    fn read(columns: &CsvColumns) -> Result<Dataset, DatasetError> {
        Dataset::from_csv_reader_mapped(EXPORT.as_bytes(), OPTIONS, columns)
    }

    #[test]
    fn a_mapped_export_reads_with_names_propensities_and_done_flags() {
        let d = read(&mapping(FeatureColumns::List(vec![
            "SysBP".into(),
            "HR".into(),
        ])))
        .unwrap();
        assert_eq!(d.feature_dim, 2);
        assert_eq!(d.feature_names, vec!["SysBP".to_owned(), "HR".to_owned()]);
        assert_eq!(d.episodes.len(), 2);
        let e = &d.episodes[0];
        assert_eq!(
            (e.id, e.end, e.steps.len()),
            (200003, EpisodeEnd::Terminated, 4)
        );
        assert_eq!((e.steps[3].action, e.steps[3].reward), (None, 0.0));
        // The terminal reward is kept, in a `done` transition.
        let tr = d.transitions();
        assert_eq!(tr.rewards[..3], [0.0, 0.0, -15.0]);
        assert_eq!(tr.done[..3], [false, false, true]);
        assert_eq!(e.steps[0].features, vec![110.5, 98.0]);
        assert_eq!(e.steps[1].action, Some(12));
        assert_eq!(e.steps[2].reward, -15.0);
        assert_eq!(e.steps[0].propensity, Some(0.25));
        assert_eq!(e.steps[2].propensity, Some(1.0));
        // An empty done flag on the last row: the episode simply stopped.
        assert_eq!(d.episodes[1].end, EpisodeEnd::Truncated);
        // The canonical JSON keeps the names and the propensities.
        let back = Dataset::from_json_slice(&d.to_json_vec()).unwrap();
        assert_eq!(back, d);
    }

    #[test]
    fn a_prefix_selects_feature_columns_in_file_order() {
        let text = "ep,t,a,r,x_hr,x_bp,note\n1,0,0,0,1,2,hello\n1,1,1,1,3,4,world\n";
        let columns = CsvColumns {
            episode: Some("ep".into()),
            step: Some("t".into()),
            action: Some("a".into()),
            reward: Some("r".into()),
            ..CsvColumns::new(FeatureColumns::Prefix("x_".into()))
        };
        let d = Dataset::from_csv_reader_mapped(text.as_bytes(), OPTIONS, &columns).unwrap();
        assert_eq!(d.feature_names, vec!["x_hr".to_owned(), "x_bp".to_owned()]);
        assert_eq!(d.episodes[0].steps[1].features, vec![3.0, 4.0]);
        assert_eq!(d.episodes[0].steps[0].propensity, None);
    }

    fn csv_err(columns: &CsvColumns, text: &str) -> (usize, Option<String>, String) {
        match Dataset::from_csv_reader_mapped(text.as_bytes(), OPTIONS, columns) {
            Err(DatasetError::Csv {
                line,
                column,
                message,
            }) => (line, column, message),
            other => panic!("expected a CSV error, got {other:?}"),
        }
    }

    #[test]
    fn mapping_errors_name_the_column() {
        let list = |names: &[&str]| {
            mapping(FeatureColumns::List(
                names.iter().map(|s| (*s).to_owned()).collect(),
            ))
        };
        let (line, column, message) = csv_err(&list(&["HR", "Weight"]), EXPORT);
        assert_eq!((line, column.as_deref()), (1, Some("Weight")));
        assert_eq!(message, "missing feature column");
        let (_, column, message) = csv_err(&list(&["HR", "prob"]), EXPORT);
        assert_eq!(column.as_deref(), Some("prob"));
        assert!(message.contains("another role"), "{message}");
        let mut m = list(&["HR"]);
        m.reward = Some("return".into());
        let (_, column, message) = csv_err(&m, EXPORT);
        assert_eq!(column.as_deref(), Some("return"));
        assert!(
            message.starts_with("missing column for the reward"),
            "{message}"
        );
        let (_, column, message) = csv_err(&mapping(FeatureColumns::Prefix("lab_".into())), EXPORT);
        assert_eq!(column, None);
        assert!(
            message.contains("no column name starts with \"lab_\""),
            "{message}"
        );
    }

    #[test]
    fn missing_values_and_bad_rows_name_row_and_column() {
        let m = mapping(FeatureColumns::List(vec!["HR".into(), "SysBP".into()]));
        let text = EXPORT.replace("200011,2,6898939800,80,135", "200011,2,6898939800,80,");
        let (line, column, message) = csv_err(&m, &text);
        assert_eq!((line, column.as_deref()), (6, Some("SysBP")));
        assert!(message.contains("not a number"), "{message}");
        // Steps must increase within an episode.
        let text = EXPORT.replace("200003,4,", "200003,2,");
        let (line, column, message) = csv_err(&m, &text);
        assert_eq!((line, column.as_deref()), (4, Some("bloc")));
        assert!(message.contains("must increase"), "{message}");
        // A done flag before the last row of an episode.
        let text = EXPORT.replace("0,0.5,0\n", "0,0.5,1\n");
        let (line, column, message) = csv_err(&m, &text);
        assert_eq!((line, column.as_deref()), (3, Some("died")));
        assert!(message.contains("not the last"), "{message}");
        // A propensity outside (0, 1] names the row and the column.
        let text = EXPORT.replace("0,0.125,", "0,1.5,");
        match Dataset::from_csv_reader_mapped(text.as_bytes(), OPTIONS, &m) {
            Err(e @ DatasetError::CsvRow { .. }) => {
                assert_eq!(e.field().as_deref(), Some("line 5, column prob"));
                assert!(e.to_string().contains("(0, 1]"), "{e}");
            }
            other => panic!("expected a row error, got {other:?}"),
        }
    }
}
