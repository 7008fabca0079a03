//! What the benchmark plots share: log-log charts in SVG, their axis spans, curves drawn as
//! lines with their points marked, and the legend box.

use plotters::prelude::*;

/// A chart with both axes logarithmic.
pub type LogChart<'a, 'b> =
    ChartContext<'a, SVGBackend<'b>, Cartesian2d<LogCoord<f64>, LogCoord<f64>>>;

/// How an axis writes its tick labels.
pub type LabelFormat<'f> = &'f dyn Fn(&f64) -> String;

/// Axis span of positive values: from `below` × the least (at least `floor`) to `above` × the
/// greatest (at least twice the start).
pub fn log_span(
    values: impl Iterator<Item = f64> + Clone,
    floor: f64,
    below: f64,
    above: f64,
) -> (f64, f64) {
    let lo = values
        .clone()
        .filter(|v| *v > 0.0)
        .fold(f64::INFINITY, f64::min)
        .max(floor)
        * below;
    let hi = values.fold(0.0, f64::max).max(lo * 2.0) * above;
    (lo, hi)
}

/// A log-log chart on `panel` with its caption and mesh.
pub fn log_chart<'a, 'b>(
    panel: &'a DrawingArea<SVGBackend<'b>, plotters::coord::Shift>,
    caption: &str,
    (x, y): ((f64, f64), (f64, f64)),
    (x_desc, y_desc): (&str, &str),
    (x_label, y_label): (LabelFormat, LabelFormat),
) -> Result<LogChart<'a, 'b>, String> {
    let mut chart = ChartBuilder::on(panel)
        .caption(caption, ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d((x.0..x.1).log_scale(), (y.0..y.1).log_scale())
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .x_label_formatter(x_label)
        .y_label_formatter(y_label)
        .draw()
        .map_err(|e| e.to_string())?;
    Ok(chart)
}

/// A curve through `points` with each point marked, in the legend as `name`.
pub fn curve<'b>(
    chart: &mut LogChart<'_, 'b>,
    points: &[(f64, f64)],
    colour: RGBColor,
    name: &str,
) -> Result<(), String> {
    chart
        .draw_series(LineSeries::new(points.to_vec(), colour.stroke_width(2)))
        .map_err(|e| e.to_string())?
        .label(name.to_string())
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour));
    chart
        .draw_series(points.iter().map(|p| Circle::new(*p, 3, colour.filled())))
        .map_err(|e| e.to_string())?;
    Ok(())
}

/// The legend box at `position`.
pub fn legend<'a, 'b: 'a>(
    chart: &mut LogChart<'a, 'b>,
    position: SeriesLabelPosition,
) -> Result<(), String> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(position)
        .draw()
        .map_err(|e| e.to_string())
}
