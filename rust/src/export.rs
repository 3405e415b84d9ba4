//! Fast writers of Storm's DRN and PRISM's explicit formats (SPEC §3 "Export"), so any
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

/// Writes PRISM's explicit `.tra` (header `states choices transitions`, then
/// `s c s' p` lines).
pub fn write_prism_tra(path: &str, m: &MdpRef<'_>) -> CoreResult<()> {
    check_structure(m)?;
    let f = File::create(path).map_err(|e| io_err(path, e))?;
    let mut w = BufWriter::with_capacity(1 << 20, f);
    let n_choices = m.indptr.len() - 1;
    let body = (|| -> std::io::Result<()> {
        writeln!(w, "{} {} {}", m.n_states, n_choices, m.data.len())?;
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
