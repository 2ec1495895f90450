//! `learner plot`: PNG training curves from `metrics.csv` (AMD, success
//! rate, curriculum stage and extrinsic reward against trained samples),
//! drawn with plotters in the font the repository ships ([`crate::font`]).

use std::io::Write;
use std::path::Path;

use thiserror::Error;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::font;
use crate::metrics;
use crate::runlog::read_csv;

#[derive(Debug, Error)]
pub enum PlotError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}: no rows to plot yet")]
    Empty(String),
    #[error("{0}: column {1:?} is missing")]
    Column(String, String),
    #[error("writing the PNG: {0}")]
    Png(#[from] png::EncodingError),
    #[error("drawing the figure: {0}")]
    Draw(String),
}

/// One curve: a name and (x, y) points; several series share a panel.
#[derive(Debug, Clone)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    /// A shaded band (x, low, high) drawn under the curve: the spread of
    /// the runs a mean curve averages.
    pub band: Vec<Band>,
}

/// One panel of a figure.
#[derive(Debug, Clone)]
pub struct Panel {
    pub title: String,
    pub series: Vec<Series>,
}

const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

fn fmt_num(v: f64) -> String {
    let a = v.abs();
    if a >= 1e6 {
        format!("{:.1}M", v / 1e6)
    } else if a >= 1e4 {
        format!("{:.0}K", v / 1e3)
    } else if a >= 100.0 || v == v.trunc() {
        format!("{v:.0}")
    } else if a >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.3}")
    }
}

fn draw_err(e: impl std::fmt::Display) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// One panel: the series as lines on shared axes, a legend when there are
/// several, "no data" when nothing is finite.
fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    p: &Panel,
) -> Result<(), PlotError> {
    let family = font::family();
    let pts: Vec<(f64, f64)> = p
        .series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    if pts.is_empty() {
        area.titled(&p.title, (family, 15)).map_err(draw_err)?;
        let (w, h) = area.dim_in_pixel();
        area.draw_text(
            "no data",
            &(family, 13).into_font().color(&BLACK),
            (w as i32 / 3, h as i32 / 2),
        )
        .map_err(draw_err)?;
        return Ok(());
    }
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in &pts {
        xmin = xmin.min(*x);
        xmax = xmax.max(*x);
        ymin = ymin.min(*y);
        ymax = ymax.max(*y);
    }
    if xmax <= xmin {
        xmax = xmin + 1.0;
    }
    if ymax <= ymin {
        ymax = ymin + 1.0;
        ymin -= 1.0;
    }
    let pad = (ymax - ymin) * 0.05;
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, (family, 15))
        .margin(8)
        .x_label_area_size(34)
        .y_label_area_size(52)
        .build_cartesian_2d(xmin..xmax, ymin - pad..ymax + pad)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_labels(5)
        .y_labels(5)
        .x_label_formatter(&|v| fmt_num(*v))
        .y_label_formatter(&|v| fmt_num(*v))
        .x_desc(metrics::SAMPLES)
        .label_style((family, 12))
        .axis_desc_style((family, 12))
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(220, 220, 220))
        .draw()
        .map_err(draw_err)?;
    for (si, s) in p.series.iter().enumerate() {
        let colour = COLOURS[si % COLOURS.len()];
        let valid: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        if s.band.len() > 1 {
            let mut outline: Vec<(f64, f64)> = s.band.iter().map(|&(x, _, hi)| (x, hi)).collect();
            outline.extend(s.band.iter().rev().map(|&(x, lo, _)| (x, lo)));
            chart
                .draw_series(std::iter::once(Polygon::new(
                    outline,
                    colour.mix(0.2).filled(),
                )))
                .map_err(draw_err)?;
        }
        chart
            .draw_series(LineSeries::new(valid, colour.stroke_width(2)))
            .map_err(draw_err)?
            .label(s.label.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 14, y)], colour.stroke_width(2))
            });
    }
    if p.series.len() > 1 {
        chart
            .configure_series_labels()
            .label_font((family, 12))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(draw_err)?;
    }
    Ok(())
}

/// Draws panels in a grid of `cols` columns and writes a PNG (plotters on
/// an RGB buffer, encoded by the png crate).
pub fn write_figure(out: impl Write, panels: &[Panel], cols: usize) -> Result<(), PlotError> {
    let (pw, ph) = (480usize, 300usize);
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols).max(1);
    let (w, h) = (pw * cols, ph * rows);
    let mut rgb = vec![255u8; w * h * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w as u32, h as u32)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        for (p, area) in panels.iter().zip(root.split_evenly((rows, cols))) {
            draw_panel(&area, p)?;
        }
        root.present().map_err(draw_err)?;
    }
    let mut enc = png::Encoder::new(out, w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header()?;
    writer.write_image_data(&rgb)?;
    writer.finish()?;
    Ok(())
}

/// A column of `metrics.csv` against `samples`, NaNs dropped.
pub fn column(path: &Path, name: &str) -> Result<Vec<(f64, f64)>, PlotError> {
    let p = path.display().to_string();
    let (header, rows) = read_csv(path).map_err(|source| PlotError::Io {
        path: p.clone(),
        source,
    })?;
    let xi = header
        .iter()
        .position(|c| c == metrics::SAMPLES)
        .ok_or_else(|| PlotError::Column(p.clone(), metrics::SAMPLES.into()))?;
    let yi = header
        .iter()
        .position(|c| c == name)
        .ok_or_else(|| PlotError::Column(p.clone(), name.into()))?;
    Ok(rows
        .iter()
        .filter_map(|r| Some((*r.get(xi)?, *r.get(yi)?)))
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect())
}

/// Moving average over `w` points (curves of noisy episode means), or over
/// 1% of the points where that is more (a run of thousands of updates would
/// otherwise draw a solid band of noise); `w` = 1 leaves the points as they are.
pub fn smooth(points: &[(f64, f64)], w: usize) -> Vec<(f64, f64)> {
    let w = if w > 1 { w.max(points.len() / 100) } else { 1 };
    (0..points.len())
        .map(|i| {
            let lo = i.saturating_sub(w - 1);
            let ys = &points[lo..=i];
            (
                points[i].0,
                ys.iter().map(|p| p.1).sum::<f64>() / ys.len() as f64,
            )
        })
        .collect()
}

/// A band's point: x, low, high.
pub type Band = (f64, f64, f64);

/// The runs' curves on one grid of `n` points over the samples every run
/// reached (linear interpolation between logged points): the mean curve
/// and the band from the lowest to the highest run at each point.
pub fn mean_band(runs: &[Vec<(f64, f64)>], n: usize) -> (Vec<(f64, f64)>, Vec<Band>) {
    let runs: Vec<&Vec<(f64, f64)>> = runs.iter().filter(|r| !r.is_empty()).collect();
    if runs.is_empty() || n < 2 {
        return (Vec::new(), Vec::new());
    }
    let lo = runs.iter().map(|r| r[0].0).fold(f64::MIN, f64::max);
    let hi = runs
        .iter()
        .map(|r| r[r.len() - 1].0)
        .fold(f64::MAX, f64::min);
    if hi <= lo {
        return (Vec::new(), Vec::new());
    }
    let at = |r: &[(f64, f64)], x: f64| -> f64 {
        let i = r.partition_point(|p| p.0 < x);
        if i == 0 {
            return r[0].1;
        }
        if i >= r.len() {
            return r[r.len() - 1].1;
        }
        let ((x0, y0), (x1, y1)) = (r[i - 1], r[i]);
        if x1 <= x0 {
            y1
        } else {
            y0 + (y1 - y0) * (x - x0) / (x1 - x0)
        }
    };
    let mut mean = Vec::with_capacity(n);
    let mut band = Vec::with_capacity(n);
    for k in 0..n {
        let x = lo + (hi - lo) * k as f64 / (n - 1) as f64;
        let ys: Vec<f64> = runs.iter().map(|r| at(r, x)).collect();
        let m = ys.iter().sum::<f64>() / ys.len() as f64;
        let (a, b) = ys
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), &y| (a.min(y), b.max(y)));
        mean.push((x, m));
        band.push((x, a, b));
    }
    (mean, band)
}

/// Runs of one recipe (its training seeds) averaged: the curves of
/// [`training_panels`] as the mean over `run_dirs` with a band from the
/// lowest to the highest run.
pub fn mean_panels(run_dirs: &[std::path::PathBuf]) -> Result<Vec<Panel>, PlotError> {
    let panel = |title: &str, col: &str, w: usize| -> Result<Panel, PlotError> {
        let curves = run_dirs
            .iter()
            .map(|d| Ok(smooth(&column(&d.join("metrics.csv"), col)?, w)))
            .collect::<Result<Vec<_>, PlotError>>()?;
        let (points, band) = mean_band(&curves, 200);
        Ok(Panel {
            title: title.to_string(),
            series: vec![Series {
                label: format!("mean of {} runs", run_dirs.len()),
                points,
                band,
            }],
        })
    };
    Ok(vec![
        panel("AMD (episode mean)", metrics::AMD, 25)?,
        panel("success rate", metrics::SUCCESS_RATE, 25)?,
        panel("curriculum stage", metrics::STAGE, 1)?,
        panel(
            "extrinsic reward per agent-step",
            metrics::EXTRINSIC_REWARD,
            5,
        )?,
    ])
}

/// Several runs on shared axes (an ablation): AMD, success rate and
/// curriculum stage against trained samples, one series per run, labelled
/// by `runs[i].0`.
pub fn compare_panels(runs: &[(String, std::path::PathBuf)]) -> Result<Vec<Panel>, PlotError> {
    let panel = |title: &str, col: &str, w: usize| -> Result<Panel, PlotError> {
        let series = runs
            .iter()
            .map(|(label, dir)| {
                Ok(Series {
                    label: label.clone(),
                    points: smooth(&column(&dir.join("metrics.csv"), col)?, w),
                    band: Vec::new(),
                })
            })
            .collect::<Result<Vec<_>, PlotError>>()?;
        Ok(Panel {
            title: title.to_string(),
            series,
        })
    };
    Ok(vec![
        panel("AMD (episode mean)", metrics::AMD, 25)?,
        panel("success rate", metrics::SUCCESS_RATE, 25)?,
        panel("curriculum stage", metrics::STAGE, 1)?,
        panel("entropy", metrics::ENTROPY, 5)?,
    ])
}

/// The standard training-curve figure of a run directory.
pub fn training_panels(run_dir: &Path) -> Result<Vec<Panel>, PlotError> {
    let csv = run_dir.join("metrics.csv");
    let one = |title: &str, col: &str, w: usize| -> Result<Panel, PlotError> {
        Ok(Panel {
            title: title.to_string(),
            series: vec![Series {
                label: col.to_string(),
                points: smooth(&column(&csv, col)?, w),
                band: Vec::new(),
            }],
        })
    };
    let panels = vec![
        one("AMD (episode mean)", metrics::AMD, 5)?,
        one("success rate", metrics::SUCCESS_RATE, 5)?,
        one("curriculum stage", metrics::STAGE, 1)?,
        one(
            "extrinsic reward per agent-step",
            metrics::EXTRINSIC_REWARD,
            5,
        )?,
    ];
    if panels
        .iter()
        .all(|p| p.series.iter().all(|s| s.points.is_empty()))
    {
        return Err(PlotError::Empty(csv.display().to_string()));
    }
    Ok(panels)
}

#[cfg(test)]
mod tests {
    use super::{mean_band, smooth};

    #[test]
    fn the_mean_of_runs_and_its_band() {
        // Two lines, y = x and y = x + 2, logged at different x: on the
        // shared range [1, 4] the mean is x + 1 and the band [x, x + 2]
        // (worked by hand).
        let a = vec![(0.0, 0.0), (2.0, 2.0), (4.0, 4.0)];
        let b = vec![(1.0, 3.0), (5.0, 7.0)];
        let (mean, band) = mean_band(&[a, b], 4);
        assert_eq!(mean.len(), 4);
        for ((x, m), (bx, lo, hi)) in mean.iter().zip(&band) {
            assert_eq!(x, bx);
            assert!((m - (x + 1.0)).abs() < 1e-12);
            assert!((lo - x).abs() < 1e-12 && (hi - (x + 2.0)).abs() < 1e-12);
        }
        assert_eq!((mean[0].0, mean[3].0), (1.0, 4.0));
        assert!(mean_band(&[], 4).0.is_empty());
    }

    #[test]
    fn the_smoothing_window_grows_with_the_run() {
        let pts =
            |n: usize| -> Vec<(f64, f64)> { (0..n).map(|i| (i as f64, (i % 2) as f64)).collect() };
        // 300 points: the window stays 5; points 1..=5 are 1,0,1,0,1.
        assert!((smooth(&pts(300), 5)[5].1 - 0.6).abs() < 1e-12);
        // 1000 points: 10 (1%); a window of 5 would give 0.4 at 500.
        assert!((smooth(&pts(1000), 5)[500].1 - 0.5).abs() < 1e-12);
        // w = 1 leaves the points as they are.
        assert_eq!(smooth(&pts(1000), 1), pts(1000));
    }
}
