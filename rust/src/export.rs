//! Fast writers of Storm's DRN and PRISM's explicit formats (docs/method.md §2), so any
//! kernel can be checked in an established model checker. Probabilities are written
//! with Rust's shortest round-trip formatting, so the reader recovers every bit.

use crate::error::{CoreError, CoreResult};
use crate::mdp::{check_structure, MdpRef};
use std::fs::File;
use std::io::{BufWriter, Write};

fn io_err(path: &str, e: std::io::Error) -> CoreError {
    CoreError::invalid("path", format!("cannot write {path}: {e}"))
}

fn check_labels(m: &MdpRef<'_>, labels: &[(String, &[bool])]) -> CoreResult<()> {
    for (name, mask) in labels {
        if mask.len() != m.n_states {
            return Err(CoreError::invalid(
                name.as_str(),
                format!(
                    "mask has {} entries, the MDP has {} states",
                    mask.len(),
                    m.n_states
                ),
            ));
        }
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return Err(CoreError::invalid(
                "labels",
                format!("label name {name:?} is not an identifier"),
            ));
        }
    }
    Ok(())
}

/// Writes the MDP in Storm's DRN format with the given state labels.
pub fn write_drn(path: &str, m: &MdpRef<'_>, labels: &[(String, &[bool])]) -> CoreResult<()> {
    check_structure(m)?;
    check_labels(m, labels)?;
    let f = File::create(path).map_err(|e| io_err(path, e))?;
    let mut w = BufWriter::with_capacity(1 << 20, f);
    let n_choices = m.indptr.len() - 1;
    let body = (|| -> std::io::Result<()> {
        write!(
            w,
            "// Exported by ctabs\n@type: MDP\n@value_type: double\n@parameters\n\n@reward_models\n\n\
             @nr_states\n{}\n@nr_choices\n{}\n@model\n",
            m.n_states, n_choices
        )?;
        for s in 0..m.n_states {
            write!(w, "state {s}")?;
            for (name, mask) in labels {
                if mask[s] {
                    write!(w, " {name}")?;
                }
            }
            writeln!(w)?;
            let (r0, r1) = (m.row_groups[s] as usize, m.row_groups[s + 1] as usize);
            for (a, r) in (r0..r1).enumerate() {
                writeln!(w, "\taction {a}")?;
                for k in m.indptr[r] as usize..m.indptr[r + 1] as usize {
                    writeln!(w, "\t\t{} : {:?}", m.indices[k], m.data[k])?;
                }
            }
        }
        w.flush()
    })();
    body.map_err(|e| io_err(path, e))
}

/// The first line of an explicit `.tra` file: the two tools disagree on it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TraHeader {
    /// PRISM (`prism -importtrans`): `states choices transitions`.
    PrismCounts,
    /// Storm (`storm --explicit`, `stormpy.build_model_from_explicit`): the model type
    /// `mdp`, no counts (Storm refuses a count line: "Unable to find model hint").
    StormModelType,
}

/// Writes an explicit `.tra`: the header of `header`, then `s c s' p` lines, states and
/// their choices in ascending order (both tools' transition-line syntax).
pub fn write_tra(path: &str, m: &MdpRef<'_>, header: TraHeader) -> CoreResult<()> {
    check_structure(m)?;
    let f = File::create(path).map_err(|e| io_err(path, e))?;
    let mut w = BufWriter::with_capacity(1 << 20, f);
    let n_choices = m.indptr.len() - 1;
    let body = (|| -> std::io::Result<()> {
        match header {
            TraHeader::PrismCounts => writeln!(w, "{} {} {}", m.n_states, n_choices, m.data.len())?,
            TraHeader::StormModelType => writeln!(w, "mdp")?,
        }
        for s in 0..m.n_states {
            let (r0, r1) = (m.row_groups[s] as usize, m.row_groups[s + 1] as usize);
            for (a, r) in (r0..r1).enumerate() {
                for k in m.indptr[r] as usize..m.indptr[r + 1] as usize {
                    writeln!(w, "{s} {a} {} {:?}", m.indices[k], m.data[k])?;
                }
            }
        }
        w.flush()
    })();
    body.map_err(|e| io_err(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tra_headers_differ_only_in_the_first_line() {
        // two states: 0 has choices {0 -> 1}, {0 -> 0 (0.5), 1 (0.5)}; 1 is absorbing
        let m = MdpRef {
            n_states: 2,
            row_groups: &[0, 2, 3],
            indptr: &[0, 1, 3, 4],
            indices: &[1, 0, 1, 1],
            data: &[1.0, 0.5, 0.5, 1.0],
            n_internal: 1,
        };
        let dir = std::env::temp_dir();
        let pid = std::process::id();
        let (p, s) = (
            dir.join(format!("ctabs-tra-prism-{pid}.tra")),
            dir.join(format!("ctabs-tra-storm-{pid}.tra")),
        );
        write_tra(p.to_str().unwrap(), &m, TraHeader::PrismCounts).unwrap();
        write_tra(s.to_str().unwrap(), &m, TraHeader::StormModelType).unwrap();
        let (tp, ts) = (
            std::fs::read_to_string(&p).unwrap(),
            std::fs::read_to_string(&s).unwrap(),
        );
        let _ = (std::fs::remove_file(&p), std::fs::remove_file(&s));
        let body = "0 0 1 1.0\n0 1 0 0.5\n0 1 1 0.5\n1 0 1 1.0\n";
        assert_eq!(tp, format!("2 3 4\n{body}"));
        assert_eq!(ts, format!("mdp\n{body}"));
    }

    #[test]
    fn debug_formatting_round_trips() {
        for &x in &[
            0.1f64,
            1.0 / 3.0,
            1e-300,
            5e-324,
            0.999_999_999_999_999_9,
            1.0,
        ] {
            let s = format!("{x:?}");
            assert_eq!(s.parse::<f64>().unwrap().to_bits(), x.to_bits(), "{s}");
        }
    }
}
