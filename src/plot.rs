//! `apex plot`: learning curves from run directories, the way people compare RL runs —
//! evaluation return against wall-clock time and against env steps, one line per run, in one
//! SVG image of two panels.
//!
//! A curve is read from a run directory's `metrics.jsonl` (one record per evaluation) or from
//! any JSON-lines file with the same keys, such as the output of
//! `../shared/peers/sb3_sac_budget.py`: `wall_s`, `env_steps` and `eval_return`; lines without
//! them (a peer's closing summary) are skipped.

use anyhow::{Context, Result, bail};
use clap::Args;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct PlotArgs {
    /// Run directories or JSON-lines files, one curve each.
    #[arg(required = true)]
    curves: Vec<PathBuf>,
    /// A name per curve, in order (default: the directory's or file's name).
    #[arg(long = "label")]
    labels: Vec<String>,
    /// The image to write.
    #[arg(long, default_value = "curves.svg")]
    out: PathBuf,
    /// A title above both panels.
    #[arg(long, default_value = "")]
    title: String,
}

/// One evaluation: when, after how many env steps, what return.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Point {
    wall_s: f64,
    env_steps: f64,
    eval_return: f64,
}

struct Curve {
    label: String,
    points: Vec<Point>,
}

/// The evaluations of `path` (a run directory or a JSON-lines file), in file order.
fn read(path: &Path) -> Result<Vec<Point>> {
    let file = match path.is_dir() {
        true => path.join("metrics.jsonl"),
        false => path.to_path_buf(),
    };
    let text =
        std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let mut points = Vec::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{}:{}: not a JSON line", file.display(), i + 1))?;
        let get = |key: &str| v.get(key).and_then(serde_json::Value::as_f64);
        if let (Some(wall_s), Some(env_steps), Some(eval_return)) =
            (get("wall_s"), get("env_steps"), get("eval_return"))
        {
            points.push(Point {
                wall_s,
                env_steps,
                eval_return,
            });
        }
    }
    if points.is_empty() {
        bail!(
            "{}: no evaluations (lines with wall_s, env_steps and eval_return)",
            file.display()
        );
    }
    Ok(points)
}

fn label_of(path: &Path) -> String {
    let stem = match path.is_dir() {
        true => path.file_name(),
        false => path.file_stem(),
    };
    stem.map_or_else(
        || path.display().to_string(),
        |s| s.to_string_lossy().into_owned(),
    )
}

/// The range of `f` over every point of every curve, with a little margin.
fn range(curves: &[Curve], f: impl Fn(&Point) -> f64) -> std::ops::Range<f64> {
    let values = curves.iter().flat_map(|c| c.points.iter().map(&f));
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    let pad = ((hi - lo) * 0.05).max(1e-9);
    (lo - pad)..(hi + pad)
}

pub fn run(args: PlotArgs) -> Result<()> {
    if !args.labels.is_empty() && args.labels.len() != args.curves.len() {
        bail!(
            "{} --label for {} curves: give one per curve or none",
            args.labels.len(),
            args.curves.len()
        );
    }
    let curves = (args.curves.iter().enumerate())
        .map(|(i, path)| {
            Ok(Curve {
                label: args
                    .labels
                    .get(i)
                    .cloned()
                    .unwrap_or_else(|| label_of(path)),
                points: read(path)?,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    draw(&curves, &args.title, &args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

/// A panel's x value of a point.
type Axis = fn(&Point) -> f64;

fn draw(curves: &[Curve], title: &str, out: &Path) -> Result<()> {
    let root = SVGBackend::new(out, (1200, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = match title.is_empty() {
        true => root,
        false => root.titled(title, ("sans-serif", 22))?,
    };
    let panels = root.split_evenly((1, 2));
    let returns = range(curves, |p| p.eval_return);
    let axes: [(&str, Axis); 2] = [
        ("wall-clock time (minutes)", |p| p.wall_s / 60.0),
        ("env steps (millions)", |p| p.env_steps / 1e6),
    ];
    for (panel, (x_label, x)) in panels.iter().zip(axes) {
        let mut chart = ChartBuilder::on(panel)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(range(curves, |p| x(p).max(0.0)), returns.clone())?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc("evaluation return")
            .draw()?;
        for (i, c) in curves.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            let line = c.points.iter().map(|p| (x(p), p.eval_return));
            chart
                .draw_series(LineSeries::new(line, color.stroke_width(2)))?
                .label(&c.label)
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_a_run_and_a_peer_and_draws_both() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("run");
        std::fs::create_dir(&run).unwrap();
        let record = |w: f64, s: u64, r: f64| {
            format!(
                r#"{{"env_steps":{s},"grad_steps":1,"wall_s":{w},"eval_return":{r},"srank":3}}"#
            )
        };
        std::fs::write(
            run.join("metrics.jsonl"),
            [record(10.0, 1000, -5.0), record(20.0, 2000, 7.5)].join("\n"),
        )
        .unwrap();
        let sb3 = dir.path().join("sb3.jsonl");
        std::fs::write(
            &sb3,
            format!(
                "{}\n{}\n",
                record(60.0, 500, 1.0),
                r#"{"env":"HalfCheetah-v5","best_eval_return":1.0}"#
            ),
        )
        .unwrap();
        let points = read(&run).unwrap();
        assert_eq!(points.len(), 2);
        assert_eq!(points[1].eval_return, 7.5);
        assert_eq!(read(&sb3).unwrap().len(), 1, "the summary line is skipped");
        let out = dir.path().join("curves.svg");
        run_plot(&[run.clone(), sb3.clone()], &out);
        let svg = std::fs::read_to_string(&out).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("run") && svg.contains("sb3"));
        assert!(svg.contains("env steps (millions)"));
        // A file with no evaluations is an error that names it.
        let empty = dir.path().join("empty.jsonl");
        std::fs::write(&empty, "{\"x\":1}\n").unwrap();
        let err = read(&empty).unwrap_err().to_string();
        assert!(
            err.contains("empty.jsonl") && err.contains("no evaluations"),
            "{err}"
        );
    }

    fn run_plot(curves: &[PathBuf], out: &Path) {
        run(PlotArgs {
            curves: curves.to_vec(),
            labels: Vec::new(),
            out: out.to_path_buf(),
            title: "t".into(),
        })
        .unwrap();
    }
}
