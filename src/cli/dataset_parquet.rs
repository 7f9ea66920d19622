//! Parquet datasets, read as the CSV they stand for: the file's rows are streamed as CSV text
//! (a header of the top-level column names, one line per row, a null as an empty field) into
//! the CSV importer, so one set of rules maps columns and refuses bad values for both formats,
//! and a Parquet file gives the same dataset as the same table saved as CSV. Integer and float
//! columns are written in their shortest round-trip form (an `f32` as the `f32` it is, so
//! `0.1f32` reads as `0.1`, as the CSV would have it), booleans as `true`/`false`, strings
//! quoted when needed. Errors are translated back to the Parquet file's terms: data rows are
//! counted from 1, and a null is called a missing value.

use std::io::Read;
use std::path::Path;

use ope::dataset::{CsvColumns, CsvOptions, Dataset, DatasetError};
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::reader::RowIter;
use parquet::record::Field;

/// Reads `path` as a Parquet table, mapped by `columns` as a CSV export would be (`None`: the
/// native CSV column names). `Err` is the one-line message to print.
pub fn read(
    path: &Path,
    options: CsvOptions,
    columns: Option<&CsvColumns>,
) -> Result<Dataset, String> {
    let file = path.display();
    let handle = std::fs::File::open(path).map_err(|e| format!("cannot read {file}: {e}"))?;
    let reader = SerializedFileReader::new(handle)
        .map_err(|e| format!("{file}: not a readable Parquet file: {e}"))?;
    let mut table = CsvText::new(Box::new(reader))
        .map_err(|e| format!("{file}: not a readable Parquet file: {e}"))?;
    let result = match columns {
        None => Dataset::from_csv_reader(&mut table, options),
        Some(columns) => Dataset::from_csv_reader_mapped(&mut table, options, columns),
    };
    result.map_err(|e| format!("{file}: {}", table.explain(e)))
}

/// A Parquet file's rows as CSV bytes, produced a batch of rows at a time.
struct CsvText {
    rows: RowIter<'static>,
    names: Vec<String>,
    /// Per column, the first data row (from 1) that holds a null.
    first_null: Vec<Option<usize>>,
    /// Data rows written so far.
    row: usize,
    buf: Vec<u8>,
    pos: usize,
}

/// Rows converted per refill of the buffer.
const BATCH: usize = 256;

impl CsvText {
    fn new(reader: Box<dyn FileReader>) -> Result<Self, parquet::errors::ParquetError> {
        // The row iterator panics on a row group it cannot open; open each one first so a
        // broken file is an error, not a panic.
        for i in 0..reader.num_row_groups() {
            reader.get_row_group(i)?;
        }
        let names: Vec<String> = reader
            .metadata()
            .file_metadata()
            .schema_descr()
            .root_schema()
            .get_fields()
            .iter()
            .map(|f| f.name().to_owned())
            .collect();
        let mut buf = Vec::new();
        for (k, name) in names.iter().enumerate() {
            if k > 0 {
                buf.push(b',');
            }
            push_text(&mut buf, name);
        }
        buf.push(b'\n');
        Ok(CsvText {
            rows: RowIter::from_file_into(reader),
            first_null: vec![None; names.len()],
            names,
            row: 0,
            buf,
            pos: 0,
        })
    }

    /// Converts the next rows into `buf`; `Ok(false)` when there are none left.
    fn refill(&mut self) -> std::io::Result<bool> {
        self.buf.clear();
        self.pos = 0;
        for _ in 0..BATCH {
            let Some(row) = self.rows.next() else {
                break;
            };
            self.row += 1;
            let row = row.map_err(|e| {
                std::io::Error::other(format!("row {}: cannot decode: {e}", self.row))
            })?;
            for (k, (_, field)) in row.get_column_iter().enumerate() {
                if k > 0 {
                    self.buf.push(b',');
                }
                if matches!(field, Field::Null) {
                    if let Some(first) = self.first_null.get_mut(k) {
                        first.get_or_insert(self.row);
                    }
                }
                push_field(&mut self.buf, field);
            }
            self.buf.push(b'\n');
        }
        Ok(!self.buf.is_empty())
    }

    /// An importer error in the Parquet file's terms: the header line is the schema, line
    /// `n + 1` is data row `n`, and an empty field that was a null is a missing value.
    fn explain(&self, e: DatasetError) -> String {
        let suffix = |column: &Option<String>| match column {
            Some(c) => format!(", column {c}"),
            None => String::new(),
        };
        match e {
            DatasetError::Csv {
                line: 1,
                column,
                message,
            } => match column {
                Some(c) => format!("column {c}: {message}"),
                None => format!("columns: {message}"),
            },
            DatasetError::Csv {
                line,
                column,
                message,
            } => {
                let row = line - 1;
                let was_null = column.as_ref().is_some_and(|c| {
                    self.names
                        .iter()
                        .position(|n| n == c)
                        .and_then(|k| self.first_null[k])
                        == Some(row)
                });
                let message = if was_null {
                    "missing value (null)".to_owned()
                } else {
                    message
                };
                format!("row {row}{}: {message}", suffix(&column))
            }
            DatasetError::CsvRow {
                line,
                column,
                source,
            } => format!("row {}, column {column}: {source}", line.saturating_sub(1)),
            DatasetError::Io { message, .. } => message,
            other => other.to_string(),
        }
    }
}

impl Read for CsvText {
    fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
        if self.pos == self.buf.len() && !self.refill()? {
            return Ok(0);
        }
        let n = out.len().min(self.buf.len() - self.pos);
        out[..n].copy_from_slice(&self.buf[self.pos..self.pos + n]);
        self.pos += n;
        Ok(n)
    }
}

/// One value as a CSV field. Types with no CSV reading of their own (dates, decimals, bytes,
/// nested values) are written as their display text, so an unmapped one is ignored and a
/// mapped one is refused by the importer, naming its row and column.
fn push_field(buf: &mut Vec<u8>, field: &Field) {
    use std::io::Write as _;
    // Writing to a Vec cannot fail.
    let _ = match field {
        Field::Null => Ok(()),
        Field::Bool(v) => write!(buf, "{v}"),
        Field::Byte(v) => write!(buf, "{v}"),
        Field::Short(v) => write!(buf, "{v}"),
        Field::Int(v) => write!(buf, "{v}"),
        Field::Long(v) => write!(buf, "{v}"),
        Field::UByte(v) => write!(buf, "{v}"),
        Field::UShort(v) => write!(buf, "{v}"),
        Field::UInt(v) => write!(buf, "{v}"),
        Field::ULong(v) => write!(buf, "{v}"),
        Field::Float16(v) => write!(buf, "{}", v.to_f32()),
        Field::Float(v) => write!(buf, "{v}"),
        Field::Double(v) => write!(buf, "{v}"),
        Field::Str(s) => {
            push_text(buf, s);
            Ok(())
        }
        other => {
            push_text(buf, &other.to_string());
            Ok(())
        }
    };
}

/// Text as one CSV field: quoted when it holds a comma, a quote or edge blanks; line breaks
/// become spaces, since the importer reads one row per line.
fn push_text(buf: &mut Vec<u8>, text: &str) {
    let text = text.replace(['\n', '\r'], " ");
    let quote =
        text.contains([',', '"']) || text.starts_with([' ', '\t']) || text.ends_with([' ', '\t']);
    if quote {
        buf.push(b'"');
        buf.extend_from_slice(text.replace('"', "\"\"").as_bytes());
        buf.push(b'"');
    } else {
        buf.extend_from_slice(text.as_bytes());
    }
}
