//! Progress bars for long commands (`eval`, `train`, `fit`, `dataset generate`): a bar with its count, rate and
//! ETA on a terminal, nothing when stderr is piped or in CI (indicatif hides a bar whose
//! target is not a terminal). Log lines that come while a bar is shown go through
//! [`ProgressBar::suspend`] so they do not tear it.

pub use indicatif::ProgressBar;
use indicatif::ProgressStyle;

/// A bar over `len` items called `unit` (e.g. "trials"), prefixed with `label`.
pub fn bar(label: &str, len: u64, unit: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    let template = format!("{{prefix}} [{{bar:30}}] {{pos}}/{{len}} {unit}, {{msg}} ({{elapsed}}, ETA {{eta}})");
    pb.set_style(
        ProgressStyle::with_template(&template).unwrap_or_else(|_| ProgressStyle::default_bar()).progress_chars("=> "),
    );
    pb.set_prefix(label.to_string());
    pb
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bar_counts_what_it_is_told() {
        let pb = bar("eval", 10, "trials");
        pb.set_position(4);
        pb.inc(1);
        assert_eq!(pb.position(), 5);
        assert_eq!(pb.length(), Some(10));
    }
}
