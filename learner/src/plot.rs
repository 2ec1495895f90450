//! `learner plot`: PNG training curves from `metrics.csv` (AMD, success
//! rate, curriculum stage and extrinsic reward against trained samples),
//! drawn with the built-in pixel font; no plotting dependency.

use std::io::Write;
use std::path::Path;

use thiserror::Error;

use crate::font::draw_text;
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
}

/// One curve: a name and (x, y) points; several series share a panel.
#[derive(Debug, Clone)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

/// One panel of a figure.
#[derive(Debug, Clone)]
pub struct Panel {
    pub title: String,
    pub series: Vec<Series>,
}

const COLOURS: [[u8; 3]; 6] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
];

/// Palette indices: 0 white, 1 black, 2 grid grey, 3.. series colours.
struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn set(&mut self, x: i64, y: i64, c: u8) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            self.px[y as usize * self.w + x as usize] = c;
        }
    }
    fn line(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, c: u8, thick: bool) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (
                (x0 + (x1 - x0) * t).round() as i64,
                (y0 + (y1 - y0) * t).round() as i64,
            );
            self.set(x, y, c);
            if thick {
                self.set(x, y + 1, c);
                self.set(x + 1, y, c);
            }
        }
    }
    fn text(&mut self, x: usize, y: usize, c: u8, s: &str) {
        draw_text(&mut self.px, self.w, x, y, 1, c, s);
    }
}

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

fn draw_panel(cv: &mut Canvas, p: &Panel, x0: usize, y0: usize, pw: usize, ph: usize) {
    let (left, top, right, bottom) = (x0 + 44, y0 + 16, x0 + pw - 8, y0 + ph - 22);
    let pts: Vec<(f64, f64)> = p
        .series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    cv.text(x0 + 44, y0 + 4, 1, &p.title.to_uppercase());
    if pts.is_empty() {
        cv.text(left + 10, (top + bottom) / 2, 1, "NO DATA");
        return;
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
    let (ymin, ymax) = (ymin - pad, ymax + pad);
    let sx = |x: f64| left as f64 + (x - xmin) / (xmax - xmin) * (right - left) as f64;
    let sy = |y: f64| bottom as f64 - (y - ymin) / (ymax - ymin) * (bottom - top) as f64;
    for i in 0..=4 {
        let yv = ymin + (ymax - ymin) * i as f64 / 4.0;
        let y = sy(yv);
        cv.line(left as f64, y, right as f64, y, 2, false);
        cv.text(x0 + 2, (y as usize).saturating_sub(2), 1, &fmt_num(yv));
        let xv = xmin + (xmax - xmin) * i as f64 / 4.0;
        let x = sx(xv);
        cv.line(x, top as f64, x, bottom as f64, 2, false);
        let label = fmt_num(xv);
        cv.text(
            (x as usize).saturating_sub(label.len() * 2),
            bottom + 4,
            1,
            &label,
        );
    }
    cv.line(
        left as f64,
        bottom as f64,
        right as f64,
        bottom as f64,
        1,
        false,
    );
    cv.line(
        left as f64,
        top as f64,
        left as f64,
        bottom as f64,
        1,
        false,
    );
    for (si, s) in p.series.iter().enumerate() {
        let c = 3 + (si % COLOURS.len()) as u8;
        let valid: Vec<&(f64, f64)> = s
            .points
            .iter()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        for w in valid.windows(2) {
            cv.line(sx(w[0].0), sy(w[0].1), sx(w[1].0), sy(w[1].1), c, true);
        }
        if valid.len() == 1 {
            cv.set(sx(valid[0].0) as i64, sy(valid[0].1) as i64, c);
        }
        if p.series.len() > 1 {
            let ly = top + 4 + si * 8;
            cv.line(
                (right - 60) as f64,
                (ly + 2) as f64,
                (right - 50) as f64,
                (ly + 2) as f64,
                c,
                true,
            );
            cv.text(right - 46, ly, 1, &s.label.to_uppercase());
        }
    }
    cv.text(right.saturating_sub(60), bottom + 12, 1, "SAMPLES");
}

/// Draws panels in a grid of `cols` columns and writes a PNG.
pub fn write_figure(out: impl Write, panels: &[Panel], cols: usize) -> Result<(), PlotError> {
    let (pw, ph) = (360, 220);
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols);
    let mut cv = Canvas {
        w: pw * cols,
        h: ph * rows.max(1),
        px: vec![0; pw * cols * ph * rows.max(1)],
    };
    for (i, p) in panels.iter().enumerate() {
        draw_panel(&mut cv, p, (i % cols) * pw, (i / cols) * ph, pw, ph);
    }
    let mut pal: Vec<[u8; 3]> = vec![[255, 255, 255], [20, 20, 20], [225, 225, 225]];
    pal.extend_from_slice(&COLOURS);
    let rgb: Vec<u8> = cv.px.iter().flat_map(|&i| pal[i as usize]).collect();
    let mut enc = png::Encoder::new(out, cv.w as u32, cv.h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header()?;
    w.write_image_data(&rgb)?;
    w.finish()?;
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
        .position(|c| c == "samples")
        .ok_or_else(|| PlotError::Column(p.clone(), "samples".into()))?;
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
                })
            })
            .collect::<Result<Vec<_>, PlotError>>()?;
        Ok(Panel {
            title: title.to_string(),
            series,
        })
    };
    Ok(vec![
        panel("AMD (episode mean)", "charts/amd", 25)?,
        panel("success rate", "charts/success_rate", 25)?,
        panel("curriculum stage", "charts/stage", 1)?,
        panel("entropy", "losses/entropy", 5)?,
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
            }],
        })
    };
    let panels = vec![
        one("AMD (episode mean)", "charts/amd", 5)?,
        one("success rate", "charts/success_rate", 5)?,
        one("curriculum stage", "charts/stage", 1)?,
        one(
            "extrinsic reward per agent-step",
            "charts/extrinsic_reward",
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
    use super::smooth;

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
