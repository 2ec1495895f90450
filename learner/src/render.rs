//! `learner render`: one episode as an animated GIF (and its last frame as a
//! PNG): walls, unknown cells, explored cells, each agent in its own colour
//! with a tinted trail, and a step / coverage counter.

use std::borrow::Cow;
use std::io::Write;

use cmappo_common::obs::{CELL_FREE, CELL_UNKNOWN, CELL_WALL};
use cmappo_common::policy::TeamPolicy;
use cmappo_common::{Action, CommonError, Env, EnvConfig, Scenario};
use thiserror::Error;

use crate::font::{draw_text, text_width};

/// Size of the header line's text, pixels per em.
const HEADER_PX: f32 = 14.0;

#[derive(Debug, Error)]
pub enum RenderError {
    #[error(transparent)]
    Env(#[from] CommonError),
    #[error("writing the GIF: {0}")]
    Gif(#[from] gif::EncodingError),
    #[error("writing the PNG: {0}")]
    Png(#[from] png::EncodingError),
    #[error("the image would be {0}x{1} pixels; use a smaller --cell")]
    TooLarge(usize, usize),
}

const UNKNOWN_FREE: u8 = 0;
const UNKNOWN_WALL: u8 = 1;
const KNOWN_WALL: u8 = 2;
const EXPLORED: u8 = 3;
const HEADER: u8 = 4;
const TEXT: u8 = 5;
const AGENT0: u8 = 6;
const TRAIL0: u8 = 16;

const AGENT_COLOURS: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [148, 103, 189],
    [23, 190, 207],
    [227, 119, 194],
    [188, 189, 34],
    [140, 86, 75],
    [0, 0, 139],
    [214, 39, 40],
];

fn palette() -> Vec<u8> {
    let mut p = vec![0u8; 256 * 3];
    let mut set = |i: u8, rgb: [u8; 3]| p[i as usize * 3..i as usize * 3 + 3].copy_from_slice(&rgb);
    set(UNKNOWN_FREE, [52, 52, 60]);
    set(UNKNOWN_WALL, [30, 30, 36]);
    set(KNOWN_WALL, [178, 58, 52]);
    set(EXPLORED, [236, 236, 226]);
    set(HEADER, [18, 18, 22]);
    set(TEXT, [250, 250, 250]);
    for (i, c) in AGENT_COLOURS.iter().enumerate() {
        set(AGENT0 + i as u8, *c);
        // Trail: the agent colour mixed 35/65 with the explored colour.
        let tint = [0, 1, 2].map(|k| ((c[k] as u16 * 35 + 236 * 65) / 100) as u8);
        set(TRAIL0 + i as u8, tint);
    }
    p
}

/// Draws team states as indexed frames.
#[derive(Debug)]
pub struct Painter {
    cell: usize,
    header: usize,
    pub width: usize,
    pub height: usize,
    /// Last agent to stand on each cell (+1), for trails.
    trail: Vec<u8>,
    label: String,
}

impl Painter {
    pub fn new(env: &Env, cell: usize, label: &str) -> Result<Self, RenderError> {
        let header = HEADER_PX as usize + 6;
        let width = env.width() * cell;
        let height = env.height() * cell + header;
        if width > u16::MAX as usize || height > u16::MAX as usize || width * height > 64 << 20 {
            return Err(RenderError::TooLarge(width, height));
        }
        let mut p = Self {
            cell,
            header,
            width,
            height,
            trail: vec![0; env.height() * env.width()],
            label: label.to_uppercase(),
        };
        p.note_positions(env);
        Ok(p)
    }

    /// Pixels per grid cell.
    pub fn cell(&self) -> usize {
        self.cell
    }

    /// Records where the agents are (their trails); [`Self::frame`] does it too.
    pub fn note_positions(&mut self, env: &Env) {
        for (i, pos) in env.positions().iter().enumerate() {
            self.trail[env.grid().index(*pos)] = i as u8 + 1;
        }
    }

    /// The frame of the current state (call after each step).
    pub fn frame(&mut self, env: &Env) -> Vec<u8> {
        self.note_positions(env);
        let mut img = vec![HEADER; self.width * self.height];
        let w = env.width();
        let team = env.team_map();
        let mut agent_at = vec![u8::MAX; team.len()];
        for (i, p) in env.positions().iter().enumerate() {
            agent_at[env.grid().index(*p)] = i as u8;
        }
        for (idx, &code) in team.iter().enumerate() {
            let colour = match code {
                CELL_UNKNOWN if env.grid().is_wall_at(idx) => UNKNOWN_WALL,
                CELL_UNKNOWN => UNKNOWN_FREE,
                CELL_WALL => KNOWN_WALL,
                CELL_FREE if self.trail[idx] > 0 => TRAIL0 + (self.trail[idx] - 1) % 10,
                _ => EXPLORED,
            };
            let (r, c) = (idx / w, idx % w);
            let (x0, y0) = (c * self.cell, self.header + r * self.cell);
            for y in y0..y0 + self.cell {
                img[y * self.width + x0..y * self.width + x0 + self.cell].fill(colour);
            }
            if agent_at[idx] != u8::MAX {
                // A filled disc-ish square, one pixel margin.
                let m = (self.cell / 6).max(1);
                let col = AGENT0 + agent_at[idx] % 10;
                for y in y0 + m..y0 + self.cell - m {
                    img[y * self.width + x0 + m..y * self.width + x0 + self.cell - m].fill(col);
                }
            }
        }
        let text = format!(
            "{} STEP {} COV {:.0}%",
            self.label,
            env.steps(),
            100.0 * env.coverage()
        );
        let px = if text_width(&text, HEADER_PX) + 6 <= self.width {
            HEADER_PX
        } else {
            HEADER_PX / 2.0
        };
        draw_text(&mut img, self.width, 3, 3, px, TEXT, &text);
        img
    }
}

/// Frames of one episode plus the finished environment.
#[derive(Debug)]
pub struct Rendered {
    pub frames: Vec<Vec<u8>>,
    pub width: usize,
    pub height: usize,
    pub env: Env,
}

/// Plays one episode, drawing every `every`-th step (the first and the last
/// frame always).
pub fn play(
    cfg: &EnvConfig,
    seed: u64,
    policy: &mut dyn TeamPolicy,
    label: &str,
    cell: usize,
    every: usize,
) -> Result<Rendered, RenderError> {
    let scenario = Scenario::generate(cfg, seed)?;
    let mut env = Env::from_scenario(cfg.clone(), scenario)?;
    let mut painter = Painter::new(&env, cell, label)?;
    let mut frames = vec![painter.frame(&env)];
    let mut actions = vec![Action::Up; env.agents()];
    policy.begin(&env);
    while !env.is_done() {
        policy.act(env.observation(), &mut actions);
        env.step(&actions)?;
        let f = painter.frame(&env);
        if (env.steps() as usize).is_multiple_of(every.max(1)) || env.is_done() {
            frames.push(f);
        }
    }
    Ok(Rendered {
        frames,
        width: painter.width,
        height: painter.height,
        env,
    })
}

/// Two episodes side by side, frame by frame, with a `gap`-pixel dark
/// stripe between them; the shorter episode holds its last frame. Returns
/// the frames and their width and height.
pub fn beside(left: &Rendered, right: &Rendered, gap: usize) -> (Vec<Vec<u8>>, usize, usize) {
    let width = left.width + gap + right.width;
    let height = left.height.max(right.height);
    let n = left.frames.len().max(right.frames.len());
    fn pick(r: &Rendered, i: usize) -> Option<&[u8]> {
        r.frames
            .get(i.min(r.frames.len().saturating_sub(1)))
            .map(Vec::as_slice)
    }
    let frames = (0..n)
        .map(|i| {
            let mut f = vec![HEADER; width * height];
            for (r, x0) in [(left, 0), (right, left.width + gap)] {
                if let Some(src) = pick(r, i) {
                    for (y, row) in src.chunks_exact(r.width).enumerate() {
                        f[y * width + x0..y * width + x0 + r.width].copy_from_slice(row);
                    }
                }
            }
            f
        })
        .collect();
    (frames, width, height)
}

/// Writes the frames as a looping GIF, `delay_cs` hundredths of a second per
/// frame and two seconds on the last one.
pub fn write_gif(
    out: impl Write,
    frames: &[Vec<u8>],
    width: usize,
    height: usize,
    delay_cs: u16,
) -> Result<(), RenderError> {
    let mut enc = gif::Encoder::new(out, width as u16, height as u16, &palette())?;
    enc.set_repeat(gif::Repeat::Infinite)?;
    for (i, f) in frames.iter().enumerate() {
        let frame = gif::Frame {
            width: width as u16,
            height: height as u16,
            buffer: Cow::Borrowed(f),
            delay: if i + 1 == frames.len() { 200 } else { delay_cs },
            ..gif::Frame::default()
        };
        enc.write_frame(&frame)?;
    }
    Ok(())
}

/// One indexed frame as RGB bytes (3 per pixel, row after row).
pub fn to_rgb(frame: &[u8]) -> Vec<u8> {
    let pal = palette();
    let mut rgb = Vec::with_capacity(frame.len() * 3);
    for &i in frame {
        rgb.extend_from_slice(&pal[i as usize * 3..i as usize * 3 + 3]);
    }
    rgb
}

/// Writes one indexed frame as an RGB PNG.
pub fn write_png(
    out: impl Write,
    frame: &[u8],
    width: usize,
    height: usize,
) -> Result<(), RenderError> {
    let rgb = to_rgb(frame);
    let mut enc = png::Encoder::new(out, width as u32, height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header()?;
    writer.write_image_data(&rgb)?;
    writer.finish()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use cmappo_common::MapKind;
    use cmappo_common::frontier::Baseline;

    #[test]
    fn two_episodes_side_by_side_keep_both_pictures_and_hold_the_shorter() {
        let cfg = EnvConfig {
            height: 8,
            width: 8,
            agents: 2,
            map_kind: MapKind::Office,
            ..EnvConfig::default()
        };
        let mut fast = Baseline::Coordinated.build(1);
        let mut slow = Baseline::Random.build(1);
        let a = play(&cfg, 3, fast.as_mut(), "a", 4, 1).unwrap();
        let b = play(&cfg, 3, slow.as_mut(), "b", 4, 1).unwrap();
        assert!(a.frames.len() < b.frames.len());
        let (frames, w, h) = beside(&a, &b, 4);
        assert_eq!((w, h), (a.width + 4 + b.width, a.height));
        assert_eq!(frames.len(), b.frames.len());
        let crop = |f: &[u8], x0: usize, cw: usize| -> Vec<u8> {
            f.chunks_exact(w)
                .flat_map(|row| row[x0..x0 + cw].to_vec())
                .collect()
        };
        let last = frames.last().unwrap();
        assert_eq!(crop(last, 0, a.width), *a.frames.last().unwrap());
        assert_eq!(crop(last, a.width + 4, b.width), *b.frames.last().unwrap());
        assert!(crop(last, a.width, 4).iter().all(|&p| p == HEADER));
        // Frame 0 shows both first frames.
        assert_eq!(crop(&frames[0], 0, a.width), a.frames[0]);
        assert_eq!(crop(&frames[0], a.width + 4, b.width), b.frames[0]);
    }
}
