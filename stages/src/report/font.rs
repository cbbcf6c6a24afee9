//! The font every plot is measured and drawn with, embedded so that PNG output needs no system
//! font (see assets/fonts/README.md for what it is and its licence).

use std::sync::OnceLock;

use plotters::style::FontStyle;

/// The family name plots use; SVG viewers fall back to their own sans-serif font.
pub const FAMILY: &str = "sans-serif";

static REGULAR: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans-subset.ttf");
static BOLD: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans-Bold-subset.ttf");

/// Registers the embedded font with plotters (once per process); plotters cannot measure or
/// draw text before this.
pub fn ensure_registered() -> Result<(), String> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FAMILY, FontStyle::Normal, REGULAR).is_ok()
            && plotters::style::register_font(FAMILY, FontStyle::Bold, BOLD).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err("the embedded plot font could not be loaded".into())
    }
}
