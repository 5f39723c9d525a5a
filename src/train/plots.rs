//! PNG plots of a training run: the learning curves (train loss, dev macro-F1 and accuracy per
//! epoch) and the dev confusion matrices (text only and text + audio), drawn with plotters'
//! bitmap backend and written atomically into the model directory.
//!
//! Text needs a TrueType font, loaded at run time (no font library is needed to build): the file
//! named by `BARGEIN_FONT`, else the first of [`FONT_PATHS`] that exists (Debian/Ubuntu:
//! `apt-get install fonts-dejavu-core`). Without one the plots are drawn without any text and
//! [`write_plots`] says so.

use super::{EpochLog, TrainError};
use crate::classify::Intent;
use plotters::prelude::*;
use plotters::style::FontStyle;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Where a sans-serif TrueType font is looked for, in order (after `BARGEIN_FONT`).
pub const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/freefont/FreeSans.ttf",
    "/Library/Fonts/Arial.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
    "C:\\Windows\\Fonts\\arial.ttf",
];

/// The plot files a model directory gets.
pub const LEARNING_CURVES: &str = "learning_curves.png";
pub const CONFUSION: &str = "confusion_dev.png";

/// The font family name the loaded font is registered under.
const FAMILY: &str = "bargein-sans";

/// Loads and registers the font once; the path it came from, or `None` without one.
fn font() -> Option<&'static Path> {
    static FONT: OnceLock<Option<PathBuf>> = OnceLock::new();
    FONT.get_or_init(|| {
        let candidates: Vec<PathBuf> = std::env::var_os("BARGEIN_FONT")
            .map(PathBuf::from)
            .into_iter()
            .chain(FONT_PATHS.iter().map(PathBuf::from))
            .collect();
        for path in candidates {
            let Ok(bytes) = std::fs::read(&path) else { continue };
            // plotters keeps the font for the life of the process
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font(FAMILY, FontStyle::Normal, bytes).is_ok() {
                return Some(path);
            }
        }
        None
    })
    .as_deref()
}

/// The font the plots' text is drawn in (loading it on first use); `None` without one.
pub fn font_path() -> Option<PathBuf> {
    font().map(Path::to_path_buf)
}

/// What [`write_plots`] wrote.
#[derive(Debug, Clone)]
pub struct Plots {
    pub files: Vec<PathBuf>,
    /// The font the text was drawn in; `None`: no font was found and the plots have no text.
    pub font: Option<PathBuf>,
}

/// One confusion matrix: rows are the true labels, columns the predicted ones (order of
/// [`Intent::ALL`]).
pub type Confusion = [[usize; 4]; 4];

fn plot_err(e: impl std::fmt::Display) -> TrainError {
    TrainError::Other(format!("plot: {e}"))
}

const W: u32 = 1100;
const H: u32 = 440;

/// Encodes an RGB buffer as PNG and writes it atomically.
fn save_png(path: &Path, rgb: &[u8], w: u32, h: u32) -> Result<(), TrainError> {
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(plot_err)?;
        writer.write_image_data(rgb).map_err(plot_err)?;
    }
    crate::data::atomic_write(path, &bytes).map_err(|e| TrainError::Other(format!("{}: {e}", path.display())))
}

/// Series colours (also used by the tests to find the curves).
pub const LOSS_COLOUR: RGBColor = RGBColor(214, 39, 40);
pub const F1_COLOUR: RGBColor = RGBColor(31, 119, 180);
pub const ACC_COLOUR: RGBColor = RGBColor(44, 160, 44);

/// The learning curves: train loss (left), dev macro-F1 and accuracy (right), best epoch marked.
pub fn learning_curves(path: &Path, epochs: &[EpochLog], best_epoch: usize, title: &str) -> Result<(), TrainError> {
    if epochs.is_empty() {
        return Err(TrainError::Other("plot: no epochs".into()));
    }
    let text = font().is_some();
    let mut buf = vec![255u8; (W * H * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (W, H)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let root = if text {
            root.titled(title, (FAMILY, 20).into_font()).map_err(plot_err)?
        } else {
            root.margin(24, 0, 0, 0)
        };
        let (left, right) = root.split_horizontally(W / 2);
        let n = epochs.len() as f64;
        let x_range = 0.5..n + 0.5;
        let max_loss = epochs.iter().map(|e| e.train_loss).fold(0.0, f64::max).max(1e-6) * 1.1;
        // left: loss
        {
            let mut b = ChartBuilder::on(&left);
            b.margin(14);
            if text {
                b.caption("train loss", (FAMILY, 16)).x_label_area_size(36).y_label_area_size(52);
            }
            let mut chart = b.build_cartesian_2d(x_range.clone(), 0.0..max_loss).map_err(plot_err)?;
            if text {
                chart
                    .configure_mesh()
                    .x_desc("epoch")
                    .x_label_formatter(&|x| format!("{x:.0}"))
                    .y_desc("loss")
                    .label_style((FAMILY, 13))
                    .axis_desc_style((FAMILY, 14))
                    .draw()
                    .map_err(plot_err)?;
            } else {
                chart.plotting_area().fill(&RGBColor(248, 248, 248)).map_err(plot_err)?;
            }
            chart
                .draw_series(LineSeries::new(
                    epochs.iter().map(|e| (e.epoch as f64, e.train_loss)),
                    LOSS_COLOUR.stroke_width(3),
                ))
                .map_err(plot_err)?;
            chart
                .draw_series(
                    epochs.iter().map(|e| Circle::new((e.epoch as f64, e.train_loss), 4, LOSS_COLOUR.filled())),
                )
                .map_err(plot_err)?;
        }
        // right: dev scores
        {
            let lo = epochs.iter().map(|e| e.dev_macro_f1.min(e.dev_accuracy)).fold(1.0, f64::min);
            let y_lo = ((lo - 0.05) * 10.0).floor().max(0.0) / 10.0;
            let mut b = ChartBuilder::on(&right);
            b.margin(14);
            if text {
                b.caption("dev (mean of text-only and text + audio)", (FAMILY, 16))
                    .x_label_area_size(36)
                    .y_label_area_size(52);
            }
            let mut chart = b.build_cartesian_2d(x_range, y_lo..1.0).map_err(plot_err)?;
            if text {
                chart
                    .configure_mesh()
                    .x_desc("epoch")
                    .x_label_formatter(&|x| format!("{x:.0}"))
                    .y_desc("score")
                    .label_style((FAMILY, 13))
                    .axis_desc_style((FAMILY, 14))
                    .draw()
                    .map_err(plot_err)?;
            } else {
                chart.plotting_area().fill(&RGBColor(248, 248, 248)).map_err(plot_err)?;
            }
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(best_epoch as f64, y_lo), (best_epoch as f64, 1.0)],
                    BLACK.mix(0.35).stroke_width(2),
                )))
                .map_err(plot_err)?;
            let f1 = chart
                .draw_series(LineSeries::new(
                    epochs.iter().map(|e| (e.epoch as f64, e.dev_macro_f1)),
                    F1_COLOUR.stroke_width(3),
                ))
                .map_err(plot_err)?;
            if text {
                f1.label("macro-F1")
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], F1_COLOUR.stroke_width(3)));
            }
            let acc = chart
                .draw_series(LineSeries::new(
                    epochs.iter().map(|e| (e.epoch as f64, e.dev_accuracy)),
                    ACC_COLOUR.stroke_width(2),
                ))
                .map_err(plot_err)?;
            if text {
                acc.label("accuracy")
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], ACC_COLOUR.stroke_width(2)));
                chart
                    .draw_series(std::iter::once(Text::new(
                        format!("best epoch {best_epoch}"),
                        (best_epoch as f64 + 0.1, 0.985),
                        (FAMILY, 13).into_font(),
                    )))
                    .map_err(plot_err)?;
                chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::LowerRight)
                    .background_style(WHITE.mix(0.9))
                    .border_style(BLACK.mix(0.4))
                    .label_font((FAMILY, 13))
                    .draw()
                    .map_err(plot_err)?;
            }
        }
        root.present().map_err(plot_err)?;
    }
    save_png(path, &buf, W, H)
}

fn short(i: Intent) -> &'static str {
    match i {
        Intent::Agreement => "agreement",
        Intent::Assistance => "assistance",
        Intent::Clarification => "clarification",
        Intent::Disruptive => "disruptive",
    }
}

/// The colour of a cell with this share of its row (white to dark blue).
pub fn cell_colour(share: f64) -> RGBColor {
    let s = share.clamp(0.0, 1.0);
    let lerp = |a: f64, b: f64| (a + (b - a) * s).round() as u8;
    RGBColor(lerp(247.0, 8.0), lerp(251.0, 48.0), lerp(255.0, 107.0))
}

/// Confusion matrices side by side (rows = true label, colour = share of the row, text = count).
pub fn confusion(path: &Path, panels: &[(&str, Confusion)], title: &str) -> Result<(), TrainError> {
    if panels.is_empty() {
        return Err(TrainError::Other("plot: no confusion matrix".into()));
    }
    let text = font().is_some();
    let w = 560 * panels.len() as u32;
    let h = 520u32;
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let root = if text {
            root.titled(title, (FAMILY, 20).into_font()).map_err(plot_err)?
        } else {
            root.margin(24, 0, 0, 0)
        };
        let areas = root.split_evenly((1, panels.len()));
        for (area, (name, m)) in areas.iter().zip(panels) {
            let (aw, _) = area.dim_in_pixel();
            // grid geometry in the panel's pixels
            let (x0, y0, cell) = (120i32, 40i32, 90i32);
            let _ = aw;
            let total: usize = m.iter().flatten().sum();
            let correct: usize = (0..4).map(|i| m[i][i]).sum();
            if text {
                let acc = if total > 0 { correct as f64 / total as f64 } else { 0.0 };
                area.draw(&Text::new(
                    format!("{name} (n {total}, accuracy {acc:.3})"),
                    (x0, 8),
                    (FAMILY, 15).into_font(),
                ))
                .map_err(plot_err)?;
            }
            for (r, row) in m.iter().enumerate() {
                let row_sum: usize = row.iter().sum();
                for (c, &v) in row.iter().enumerate() {
                    let share = if row_sum > 0 { v as f64 / row_sum as f64 } else { 0.0 };
                    let (cx, cy) = (x0 + c as i32 * cell, y0 + r as i32 * cell);
                    area.draw(&Rectangle::new([(cx, cy), (cx + cell, cy + cell)], cell_colour(share).filled()))
                        .map_err(plot_err)?;
                    area.draw(&Rectangle::new([(cx, cy), (cx + cell, cy + cell)], BLACK.mix(0.25)))
                        .map_err(plot_err)?;
                    if text {
                        let colour = if share > 0.5 { WHITE } else { BLACK };
                        let style = TextStyle::from((FAMILY, 16).into_font()).color(&colour);
                        area.draw(&Text::new(format!("{v}"), (cx + 12, cy + 26), style.clone())).map_err(plot_err)?;
                        let small = TextStyle::from((FAMILY, 12).into_font()).color(&colour);
                        area.draw(&Text::new(format!("{:.0}%", share * 100.0), (cx + 12, cy + 52), small))
                            .map_err(plot_err)?;
                    }
                }
            }
            if text {
                for (k, intent) in Intent::ALL.iter().enumerate() {
                    let style = (FAMILY, 13).into_font();
                    area.draw(&Text::new(short(*intent), (8, y0 + k as i32 * cell + cell / 2 - 6), style.clone()))
                        .map_err(plot_err)?;
                    area.draw(&Text::new(short(*intent), (x0 + k as i32 * cell + 4, y0 + 4 * cell + 8), style.clone()))
                        .map_err(plot_err)?;
                }
                area.draw(&Text::new("predicted", (x0 + 2 * cell - 30, y0 + 4 * cell + 30), (FAMILY, 14).into_font()))
                    .map_err(plot_err)?;
                area.draw(&Text::new("rows: true label", (8, y0 + 4 * cell + 30), (FAMILY, 12).into_font()))
                    .map_err(plot_err)?;
            }
        }
        root.present().map_err(plot_err)?;
    }
    save_png(path, &buf, w, h)
}

/// Writes [`LEARNING_CURVES`] and [`CONFUSION`] into `dir`.
pub fn write_plots(
    dir: &Path,
    name: &str,
    epochs: &[EpochLog],
    best_epoch: usize,
    dev_text: &Confusion,
    dev_audio: Option<&Confusion>,
) -> Result<Plots, TrainError> {
    let curves = dir.join(LEARNING_CURVES);
    learning_curves(&curves, epochs, best_epoch, &format!("{name}: learning curves"))?;
    let mut panels = vec![("dev, text only", *dev_text)];
    if let Some(a) = dev_audio {
        panels.push(("dev, text + audio", *a));
    }
    let conf = dir.join(CONFUSION);
    confusion(&conf, &panels, &format!("{name}: confusion on dev (best epoch {best_epoch}, argmax of the student)"))?;
    Ok(Plots { files: vec![curves, conf], font: font().map(Path::to_path_buf) })
}
