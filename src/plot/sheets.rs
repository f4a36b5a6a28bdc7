//! The two sheets `octorm plot` writes for a set of runs: episode returns and losses.

use super::data::{Curve, Overlays, PlotError, Series, loss_names};
use super::draw;
use std::path::{Path, PathBuf};

/// The files [`write_sheets`] wrote, with their sizes in pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Written {
    pub path: PathBuf,
    pub size: (u32, u32),
    pub what: String,
}

/// Writes `returns.png` (episode return against env steps, with `overlays`' eval results and
/// baselines) and `losses.png` (one panel per loss) into `out`; a sheet with nothing to show
/// yet is left out.
pub fn write_sheets(
    series: &[Series],
    overlays: &Overlays,
    window: usize,
    out: &Path,
) -> Result<Vec<Written>, PlotError> {
    let mut written = Vec::new();
    let returns: Vec<Curve> = series.iter().map(|s| s.curve(None, window)).collect();
    let evals = overlays.evals.iter().any(|e| !e.points.is_empty());
    if returns.iter().any(|c| !c.is_empty()) || evals {
        let path = out.join("returns.png");
        let title = if series.is_empty() {
            "evaluation return".to_string()
        } else {
            format!("episode return (mean of the last {window} episodes)")
        };
        let size = draw::returns_sheet(series, &returns, overlays, &title, &path)?;
        written.push(Written {
            path,
            size,
            what: "episode returns".into(),
        });
    }
    let names = loss_names(series);
    if !names.is_empty() {
        let panels: Vec<(String, Vec<Curve>)> = names
            .iter()
            .map(|n| {
                let curves = series.iter().map(|s| s.curve(Some(n), window)).collect();
                (n.clone(), curves)
            })
            .collect();
        let path = out.join("losses.png");
        let title = format!("losses (mean of the last {window} logged values)");
        let size = draw::loss_sheet(series, &panels, &title, &path)?;
        written.push(Written {
            path,
            size,
            what: format!("{} losses", names.len()),
        });
    }
    if written.is_empty() {
        let runs: Vec<String> = series
            .iter()
            .flat_map(|s| &s.runs)
            .map(|m| m.path.display().to_string())
            .collect();
        return Err(PlotError::Nothing {
            runs: runs.join(", "),
        });
    }
    Ok(written)
}
