//! Printing an error for a person: what `limbrigd` and `limbrig` print when they stop.

/// The error and its causes, as `{:#}` prints them but without repeats: most library errors
/// here name their cause in their own message (so that a plain `{}` is complete), and `{:#}`
/// would print that cause a second time. A cause whose text its direct parent's message
/// already holds is left out.
#[must_use]
pub fn chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    let mut parent = String::new();
    for cause in e.chain() {
        let msg = cause.to_string();
        if !parent.contains(&msg) {
            if !out.is_empty() {
                out.push_str(": ");
            }
            out.push_str(&msg);
        }
        parent = msg;
    }
    out
}

#[cfg(test)]
mod tests {
    #[derive(Debug, thiserror::Error)]
    #[error("cannot read {path}: {source}")]
    struct ReadError {
        path: String,
        source: std::io::Error,
    }

    #[test]
    fn a_cause_the_message_already_names_is_printed_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let e = anyhow::Error::new(ReadError {
            path: "/x.toml".into(),
            source: io,
        })
        .context("loading the configuration");
        assert_eq!(
            super::chain(&e),
            "loading the configuration: cannot read /x.toml: no such file"
        );
        assert_eq!(format!("{e:#}").matches("no such file").count(), 2);
        let plain = anyhow::anyhow!("refused").context("connecting");
        assert_eq!(super::chain(&plain), "connecting: refused");
        // Only the direct parent counts: a cause repeating an earlier, unrelated context stays.
        let deep = anyhow::anyhow!("timed out")
            .context("reading the reply")
            .context("timed out");
        assert_eq!(
            super::chain(&deep),
            "timed out: reading the reply: timed out"
        );
    }
}
