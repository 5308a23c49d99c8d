//! `worker plot`: the per-depth loss curves of a run as a PNG, without
//! Grafana.
//!
//! ```text
//! worker plot --run runs/tiny-cpu [--out loss.png] [--smooth 0.9] [--size 1200x800]
//! ```
//!
//! Reads `<run>/metrics.jsonl` (rank 0 writes one JSON line per step:
//! `{"step", "losses": {"video", "action", "mcp": [..], "total"}, ...}`) and
//! draws two panels: the loss of the main model (video, and action if the
//! model has actions) and of every MCP depth against the step, and each
//! MCP depth's loss over the main model's video loss (the dashboard's "MCP /
//! main loss ratio").
//!
//! Conventions, shared with the dashboards (docs/observability.md):
//! - an MCP depth whose loss is exactly 0 had no frames in that step (the
//!   chunk size M left the k-th next chunk outside the clip), so the point
//!   is left out rather than drawn at 0;
//! - a resumed run appends to the same log, and a restart from an older
//!   checkpoint repeats steps: the last line written for a step wins.
//!
//! Axis text uses DejaVu Sans (a 24 KiB ASCII subset embedded in the binary,
//! `worker/assets/fonts/`), through plotters' `ab_glyph` backend: no system
//! fonts or font libraries are needed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::FontStyle;
use serde::Deserialize;
use thiserror::Error;

/// The embedded font (see `worker/assets/fonts/LICENSE.txt`).
const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans-subset.ttf");
/// The family name the charts ask plotters for.
const FAMILY: &str = "sans-serif";

/// Default picture size, pixels: wide enough for a legend beside 4 depths.
pub const DEFAULT_SIZE: (u32, u32) = (1200, 800);

#[derive(Debug, Error)]
pub enum PlotError {
    #[error("reading {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}:{line}: not a metrics line: {msg}")]
    Parse { path: PathBuf, line: usize, msg: String },
    #[error("{path}: no training steps logged yet (is job.metrics_log on, and has rank 0 finished a step?)")]
    Empty { path: PathBuf },
    #[error("drawing {path}: {msg}")]
    Draw { path: PathBuf, msg: String },
    #[error("{0}")]
    Usage(String),
}

impl PlotError {
    /// The documented exit code of `worker plot` for this failure.
    pub fn exit(&self) -> crate::exit::Exit {
        match self {
            PlotError::Draw { .. } => crate::exit::Exit::Failure,
            _ => crate::exit::Exit::Usage,
        }
    }
}

/// The loss fields of one `metrics.jsonl` line (other fields are ignored).
#[derive(Debug, Deserialize)]
struct Line {
    step: u64,
    losses: LineLosses,
}

#[derive(Debug, Deserialize)]
struct LineLosses {
    video: f64,
    #[serde(default)]
    action: Option<f64>,
    #[serde(default)]
    mcp: Vec<f64>,
}

/// Loss curves of one run, one entry per step (sorted, deduplicated).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LossCurves {
    pub steps: Vec<u64>,
    /// Main model, video stream (depth 0).
    pub video: Vec<f64>,
    /// Main model, action stream (`None` for models without actions).
    pub action: Vec<Option<f64>>,
    /// `mcp[k][i]`: depth k+1 at `steps[i]`; `None` when the depth had no frames.
    pub mcp: Vec<Vec<Option<f64>>>,
}

impl LossCurves {
    /// Parses a `metrics.jsonl`; blank lines are skipped, the last line of a
    /// repeated step wins.
    pub fn read(path: &Path) -> Result<Self, PlotError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| PlotError::Read { path: path.to_path_buf(), source })?;
        let mut by_step: BTreeMap<u64, LineLosses> = BTreeMap::new();
        for (i, raw) in text.lines().enumerate() {
            if raw.trim().is_empty() {
                continue;
            }
            let line: Line = serde_json::from_str(raw).map_err(|e| PlotError::Parse {
                path: path.to_path_buf(),
                line: i + 1,
                msg: e.to_string(),
            })?;
            by_step.insert(line.step, line.losses);
        }
        if by_step.is_empty() {
            return Err(PlotError::Empty { path: path.to_path_buf() });
        }
        let depths = by_step.values().map(|l| l.mcp.len()).max().unwrap_or(0);
        let mut c = LossCurves { mcp: vec![Vec::with_capacity(by_step.len()); depths], ..Default::default() };
        for (step, l) in by_step {
            c.steps.push(step);
            c.video.push(l.video);
            c.action.push(l.action);
            for (k, series) in c.mcp.iter_mut().enumerate() {
                // 0 = the depth had no frames this step (see the module docs)
                series.push(l.mcp.get(k).copied().filter(|v| *v != 0.0));
            }
        }
        Ok(c)
    }

    /// Every drawn series: (label, points), main model first.
    fn series(&self) -> Vec<(String, Vec<(f64, f64)>)> {
        let pts = |vals: &mut dyn Iterator<Item = Option<f64>>| -> Vec<(f64, f64)> {
            self.steps
                .iter()
                .zip(vals)
                .filter_map(|(s, v)| v.filter(|v| v.is_finite()).map(|v| (*s as f64, v)))
                .collect()
        };
        let mut out = vec![("main · video (depth 0)".to_string(), pts(&mut self.video.iter().map(|v| Some(*v))))];
        if self.action.iter().any(Option::is_some) {
            out.push(("main · action".to_string(), pts(&mut self.action.iter().copied())));
        }
        for (k, s) in self.mcp.iter().enumerate() {
            out.push((format!("MCP depth {}", k + 1), pts(&mut s.iter().copied())));
        }
        out
    }

    /// MCP depth k over the main video loss, per step.
    fn ratios(&self) -> Vec<(String, Vec<(f64, f64)>)> {
        self.mcp
            .iter()
            .enumerate()
            .map(|(k, s)| {
                let pts = self
                    .steps
                    .iter()
                    .zip(s.iter().zip(&self.video))
                    .filter_map(|(st, (m, v))| m.map(|m| (*st as f64, m / v)).filter(|(_, r)| r.is_finite()))
                    .collect();
                (format!("depth {} / main", k + 1), pts)
            })
            .collect()
    }
}

/// Exponential moving average with bias correction (TensorBoard's smoothing):
/// `alpha` = 0 leaves the points as they are.
pub fn smooth(points: &[(f64, f64)], alpha: f64) -> Vec<(f64, f64)> {
    if alpha <= 0.0 {
        return points.to_vec();
    }
    let mut ema = 0.0;
    let mut weight = 0.0;
    points
        .iter()
        .map(|&(x, y)| {
            ema = alpha * ema + (1.0 - alpha) * y;
            weight = alpha * weight + (1.0 - alpha);
            (x, ema / weight)
        })
        .collect()
}

/// Options of a picture.
#[derive(Clone, Debug)]
pub struct PlotOptions {
    /// Width × height, pixels.
    pub size: (u32, u32),
    /// EMA smoothing factor in [0, 1); the raw points are drawn faintly behind.
    pub smooth: f64,
    /// Title; the default names the run directory.
    pub title: Option<String>,
}

impl Default for PlotOptions {
    fn default() -> Self {
        Self { size: DEFAULT_SIZE, smooth: 0.0, title: None }
    }
}

/// One colour per series: main model first, then the depths (Tableau 10).
const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(127, 127, 127),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
];

fn register_font() -> Result<(), String> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    if ok {
        Ok(())
    } else {
        Err("the embedded font does not parse".into())
    }
}

/// (min, max) of the y values, padded 5%; (0, 1) when there are none.
fn y_range(series: &[(String, Vec<(f64, f64)>)]) -> (f64, f64) {
    let ys = series.iter().flat_map(|(_, p)| p.iter().map(|q| q.1));
    let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), y| (lo.min(y), hi.max(y)));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-3);
    ((lo - pad).max(0.0), hi + pad)
}

/// Draws one panel: `series` against the step on `area`.
fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    caption: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
    color_offset: usize,
    x_max: f64,
    alpha: f64,
) -> Result<(), String> {
    let (y0, y1) = y_range(series);
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FAMILY, 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(64)
        .build_cartesian_2d(0.0..x_max, y0..y1)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("step")
        .y_desc(y_label)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| format!("{y:.2}"))
        .label_style((FAMILY, 15))
        .axis_desc_style((FAMILY, 17))
        .bold_line_style(RGBColor(225, 225, 225))
        .light_line_style(TRANSPARENT)
        .draw()
        .map_err(|e| e.to_string())?;
    for (i, (label, pts)) in series.iter().enumerate() {
        let color = COLORS[(i + color_offset) % COLORS.len()];
        if alpha > 0.0 {
            chart.draw_series(LineSeries::new(pts.iter().copied(), color.mix(0.25))).map_err(|e| e.to_string())?;
        } else {
            // markers show where a depth with gaps (0 = no frames) has points
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 2, color.filled()))).map_err(|e| e.to_string())?;
        }
        chart
            .draw_series(LineSeries::new(smooth(pts, alpha), color.stroke_width(2)))
            .map_err(|e| e.to_string())?
            .label(label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FAMILY, 15))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(200, 200, 200))
        .draw()
        .map_err(|e| e.to_string())?;
    Ok(())
}

/// Renders `curves` to the PNG `out`.
pub fn render_png(curves: &LossCurves, out: &Path, opts: &PlotOptions) -> Result<(), PlotError> {
    let err = |msg: String| PlotError::Draw { path: out.to_path_buf(), msg };
    if !(0.0..1.0).contains(&opts.smooth) {
        return Err(PlotError::Usage(format!("--smooth {} is outside [0, 1)", opts.smooth)));
    }
    let (w, h) = opts.size;
    if w < 300 || h < 300 {
        return Err(PlotError::Usage(format!("--size {w}x{h}: at least 300x300 pixels")));
    }
    register_font().map_err(err)?;
    if let Some(dir) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
    }
    let x_max = curves.steps.last().copied().unwrap_or(1).max(1) as f64;
    let root = BitMapBackend::new(out, opts.size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let title = opts.title.clone().unwrap_or_else(|| "Per-depth training loss".to_string());
    let root = root.titled(&title, (FAMILY, 26)).map_err(|e| err(e.to_string()))?;
    let (top, bottom) = root.split_vertically((h as f64 * 0.58) as u32);
    let smoothing = if opts.smooth > 0.0 { format!(" (EMA {})", opts.smooth) } else { String::new() };
    panel(&top, &format!("loss by depth{smoothing}"), "loss", &curves.series(), 0, x_max, opts.smooth).map_err(err)?;
    let ratios = curves.ratios();
    if ratios.iter().any(|(_, p)| !p.is_empty()) {
        // the depth colours of the top panel: skip main video (and action)
        let offset = if curves.action.iter().any(Option::is_some) { 2 } else { 1 };
        panel(&bottom, "MCP / main loss ratio", "ratio", &ratios, offset, x_max, opts.smooth).map_err(err)?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// `worker plot --run DIR [--out PNG]`: reads `DIR/metrics.jsonl`, writes
/// the picture (default `DIR/loss.png`) and returns its path.
pub fn run(run_dir: &Path, out: Option<&Path>, opts: &PlotOptions) -> Result<PathBuf, PlotError> {
    let log = if run_dir.is_file() { run_dir.to_path_buf() } else { run_dir.join("metrics.jsonl") };
    let curves = LossCurves::read(&log)?;
    let out = out.map(Path::to_path_buf).unwrap_or_else(|| log.with_file_name("loss.png"));
    let mut opts = opts.clone();
    if opts.title.is_none() {
        let name =
            log.parent().and_then(|p| p.file_name()).map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let last = curves.steps.last().copied().unwrap_or(0);
        opts.title =
            Some(format!("Per-depth training loss — {name} ({} steps logged, last step {last})", curves.steps.len()));
    }
    render_png(&curves, &out, &opts)?;
    Ok(out)
}

/// One panel of [`render_panels`]: caption, y-axis label, and named series
/// of (x, y) points.
pub type Panel = (String, String, Vec<(String, Vec<(f64, f64)>)>);

/// Renders panels stacked vertically, sharing the x range `0..x_max` (e.g.
/// the convergence study's curves per fps).
pub fn render_panels(out: &Path, title: &str, size: (u32, u32), x_max: f64, panels: &[Panel]) -> Result<(), PlotError> {
    let err = |msg: String| PlotError::Draw { path: out.to_path_buf(), msg };
    register_font().map_err(err)?;
    if let Some(dir) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
    }
    let root = BitMapBackend::new(out, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let root = root.titled(title, (FAMILY, 26)).map_err(|e| err(e.to_string()))?;
    let areas = root.split_evenly((panels.len().max(1), 1));
    for (area, (caption, y_label, series)) in areas.iter().zip(panels) {
        panel(area, caption, y_label, series, 0, x_max.max(1.0), 0.0).map_err(err)?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// Parses `WIDTHxHEIGHT`.
pub fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(|| format!("{s:?}: expected WIDTHxHEIGHT, e.g. 1200x800"))?;
    let p = |v: &str| v.trim().parse::<u32>().map_err(|_| format!("{s:?}: {v:?} is not a pixel count"));
    Ok((p(w)?, p(h)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(step: u64, video: f64, mcp: &[f64]) -> String {
        serde_json::json!({"step": step, "losses": {"video": video, "action": 0.5, "mcp": mcp, "total": 1.0}, "lr": 1e-3}).to_string()
    }

    #[test]
    fn later_lines_win_and_zero_depths_are_gaps() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        let text =
            [line(1, 1.0, &[1.2, 0.0]), line(2, 0.9, &[1.1, 1.3]), String::new(), line(2, 0.8, &[1.0, 0.0])].join("\n");
        std::fs::write(&p, text).unwrap();
        let c = LossCurves::read(&p).unwrap();
        assert_eq!(c.steps, vec![1, 2]);
        assert_eq!(c.video, vec![1.0, 0.8]);
        assert_eq!(c.mcp, vec![vec![Some(1.2), Some(1.0)], vec![None, None]]);
        assert_eq!(c.ratios()[0].1, vec![(1.0, 1.2), (2.0, 1.25)]);
    }

    #[test]
    fn renders_a_png() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        let text: Vec<String> =
            (1..=30).map(|s| line(s, 1.0 / s as f64, &[1.5 / s as f64, 2.0 / s as f64, 0.0])).collect();
        std::fs::write(&p, text.join("\n")).unwrap();
        let out = run(dir.path(), None, &PlotOptions { smooth: 0.5, ..Default::default() }).unwrap();
        assert_eq!(out, dir.path().join("loss.png"));
        let bytes = std::fs::read(&out).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        // IHDR: width and height, big-endian
        assert_eq!(u32::from_be_bytes(bytes[16..20].try_into().unwrap()), DEFAULT_SIZE.0);
        assert_eq!(u32::from_be_bytes(bytes[20..24].try_into().unwrap()), DEFAULT_SIZE.1);
    }

    #[test]
    fn bad_input_names_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        std::fs::write(&p, format!("{}\nnot json\n", line(1, 1.0, &[]))).unwrap();
        let e = LossCurves::read(&p).unwrap_err().to_string();
        assert!(e.contains("metrics.jsonl:2:"), "{e}");
        std::fs::write(&p, "\n").unwrap();
        assert!(matches!(LossCurves::read(&p), Err(PlotError::Empty { .. })));
        assert!(parse_size("800x600").unwrap() == (800, 600) && parse_size("800").is_err());
    }

    #[test]
    fn smoothing_is_bias_corrected() {
        let s = smooth(&[(0.0, 2.0), (1.0, 2.0)], 0.9);
        assert!((s[0].1 - 2.0).abs() < 1e-12 && (s[1].1 - 2.0).abs() < 1e-12);
    }
}
