//! The one font of the figures: DejaVu Sans Mono (assets/, with its
//! licence), built into the binary so that a bare machine draws the same
//! text. `learner plot` draws with it through plotters (registered as
//! [`FAMILY`]); `learner render` writes its frame headers with
//! [`draw_text`], a coverage-thresholded rasterisation through ab_glyph
//! (the GIF frames are palette images).

use ab_glyph::{Font, FontRef, PxScale, ScaleFont};

/// The font file.
pub const FONT: &[u8] = include_bytes!("../assets/DejaVuSansMono.ttf");

/// The name plotters knows it by.
pub const FAMILY: &str = "cmappo-mono";

/// Registers the font with plotters once and returns its family name.
pub fn family() -> &'static str {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TrueType file (tests check it); a failure
        // would leave plotters on its own fallback, not stop the plot.
        let _ = plotters::style::register_font(FAMILY, plotters::style::FontStyle::Normal, FONT);
    });
    FAMILY
}

fn font() -> Option<FontRef<'static>> {
    FontRef::try_from_slice(FONT).ok()
}

/// Width in pixels of `text` at `px` pixels per em.
pub fn text_width(text: &str, px: f32) -> usize {
    let Some(f) = font() else { return 0 };
    let f = f.as_scaled(PxScale::from(px));
    text.chars()
        .map(|c| f.h_advance(f.glyph_id(c)))
        .sum::<f32>()
        .ceil() as usize
}

/// Writes `text` at `px` pixels per em with its top-left corner at (x, y)
/// into the `width`-wide palette image `img` as colour `colour`: every
/// pixel a glyph covers by half or more. Pixels outside the image are
/// skipped.
pub fn draw_text(
    img: &mut [u8],
    width: usize,
    x: usize,
    y: usize,
    px: f32,
    colour: u8,
    text: &str,
) {
    let Some(f) = font() else { return };
    let scaled = f.as_scaled(PxScale::from(px));
    let height = img.len() / width.max(1);
    let mut pen = x as f32;
    let baseline = y as f32 + scaled.ascent();
    for c in text.chars() {
        let id = scaled.glyph_id(c);
        let glyph = id.with_scale_and_position(PxScale::from(px), ab_glyph::point(pen, baseline));
        pen += scaled.h_advance(id);
        let Some(outline) = f.outline_glyph(glyph) else {
            continue;
        };
        let bounds = outline.px_bounds();
        outline.draw(|gx, gy, coverage| {
            let (px_x, px_y) = (
                bounds.min.x as i64 + gx as i64,
                bounds.min.y as i64 + gy as i64,
            );
            if coverage >= 0.5
                && px_x >= 0
                && px_y >= 0
                && (px_x as usize) < width
                && (px_y as usize) < height
            {
                img[px_y as usize * width + px_x as usize] = colour;
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_font_parses_and_draws() {
        assert!(font().is_some());
        // A monospaced font: every glyph advances the same.
        assert_eq!(text_width("iiii", 14.0), text_width("MMMM", 14.0));
        let w = text_width("STEP 12", 14.0);
        assert!((40..80).contains(&w), "{w}");
        let mut img = vec![0u8; 100 * 20];
        draw_text(&mut img, 100, 2, 2, 14.0, 7, "STEP 12");
        let lit = img.iter().filter(|&&p| p == 7).count();
        assert!(lit > 30, "{lit} pixels");
        // Nothing beyond the text's width.
        for y in 0..20 {
            assert!(img[y * 100 + w + 4..(y + 1) * 100].iter().all(|&p| p == 0));
        }
    }
}
