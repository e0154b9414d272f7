//! `rayemb plot`: box plots of per-view errors from JSON lines (`rayemb evaluate`'s, or the
//! examples' `register_eval`), one box per group of views, to compare runs or variants of a
//! benchmark at a glance.

use std::path::PathBuf;

use crate::CliError;

/// Box plots of a per-view error from JSON-lines files.
#[derive(clap::Args)]
pub(crate) struct PlotArgs {
    /// JSON-lines files, one object per view (lines without the key, such as summaries, are
    /// skipped).
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// The field to plot (mm; drawn on a log axis with the 10 mm gross-failure line).
    #[arg(long, default_value = "mtre_mm")]
    key: String,
    /// How views are grouped: `file` (one box per file) or `case` (by the view's `case` name
    /// without its trailing `caseNNN`, so that `scatter-1-case003` joins `scatter-1`).
    #[arg(long, default_value = "file")]
    group_by: String,
    /// The figure's title.
    #[arg(long, default_value = "mTRE per group")]
    title: String,
    /// The PNG to write.
    #[arg(long)]
    out: PathBuf,
}

/// `name` without a trailing `caseNNN` and the separator before it.
fn group_of_case(name: &str) -> String {
    let trimmed = name.trim_end_matches(|c: char| c.is_ascii_digit());
    match trimmed.strip_suffix("case") {
        Some(prefix) if trimmed.len() < name.len() => {
            let p = prefix.trim_end_matches(['-', '_', '/']);
            if p.is_empty() { "all".to_string() } else { p.to_string() }
        }
        _ => name.to_string(),
    }
}

pub(crate) fn plot(args: PlotArgs) -> Result<(), CliError> {
    let by_case = match args.group_by.as_str() {
        "file" => false,
        "case" => true,
        other => return Err(CliError::Input(format!("--group-by {other}: expected file or case"))),
    };
    let mut groups: Vec<(String, Vec<Option<f64>>)> = Vec::new();
    for path in &args.files {
        let text = std::fs::read_to_string(path).map_err(crate::input(path.display()))?;
        let stem = path.file_stem().map_or_else(|| path.display().to_string(), |s| s.to_string_lossy().into_owned());
        for (n, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let v: serde_json::Value =
                serde_json::from_str(line).map_err(crate::input(format!("{} line {}", path.display(), n + 1)))?;
            let Some(value) = v.get(&args.key) else { continue };
            // A view without a finite value (not registered) is drawn as the failure it is.
            let value = value.as_f64().filter(|x| x.is_finite() && *x > 0.0);
            let name = match (by_case, v.get("case").and_then(|c| c.as_str())) {
                (true, Some(case)) => group_of_case(case),
                (true, None) => continue,
                (false, _) => stem.clone(),
            };
            match groups.iter_mut().find(|(g, _)| *g == name) {
                Some((_, values)) => values.push(value),
                None => groups.push((name, vec![value])),
            }
        }
    }
    if groups.is_empty() {
        return Err(CliError::Input(format!("no line of {:?} has the key {:?}", args.files, args.key)));
    }
    crate::figures::mtre_boxplot(&args.out, &args.title, &groups)
        .map_err(|e| CliError::Failed(format!("figure: {e}")))?;
    let summary: Vec<_> = groups
        .iter()
        .map(|(g, v)| {
            // A view without a value counts as the worst: the median of the rest would flatter.
            let f: Vec<f64> = v.iter().map(|x| x.unwrap_or(f64::MAX)).collect();
            let median = rayemb::geom::median(&f).map_err(|e| CliError::Failed(format!("median of {g}: {e}")))?;
            Ok(serde_json::json!({"group": g, "views": v.len(), "median": median}))
        })
        .collect::<Result<_, CliError>>()?;
    println!("{}", serde_json::json!({"figure": args.out, "groups": summary}));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::group_of_case;

    #[test]
    fn cases_group_by_their_prefix() {
        assert_eq!(group_of_case("scatter-1-case003"), "scatter-1");
        assert_eq!(group_of_case("noise-150-case012"), "noise-150");
        assert_eq!(group_of_case("case007"), "all");
        assert_eq!(group_of_case("view_a"), "view_a");
        assert_eq!(group_of_case("kvp-60"), "kvp-60");
    }
}
