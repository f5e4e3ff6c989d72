//! Printing an error with its causes, each said once.
//!
//! Many error types both embed their source's text in their own message (`"{path}: {source}"`)
//! and return that source from [`std::error::Error::source`]; printing the chain naively says
//! the cause twice ("Is a directory (os error 21): Is a directory (os error 21)"). The fix is
//! here, once, for every error the binary prints: a cause whose text is already contained in a
//! message printed before it adds nothing and is left out.

use std::error::Error;

/// `error` and its causes joined by ": ", leaving out each cause whose text an earlier part
/// already contains.
pub fn render_chain(error: &(dyn Error + 'static)) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut next: Option<&(dyn Error + 'static)> = Some(error);
    while let Some(e) = next {
        let text = e.to_string();
        let said = text.is_empty() || parts.iter().any(|p| p.contains(text.as_str()));
        if !said {
            parts.push(text);
        }
        next = e.source();
    }
    parts.join(": ")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An error that embeds its source's text and also returns it as the source.
    #[derive(Debug, thiserror::Error)]
    #[error("{path}: {source}")]
    struct Embeds {
        path: String,
        source: std::io::Error,
    }

    /// An error that only returns its source.
    #[derive(Debug, thiserror::Error)]
    #[error("reading the rig")]
    struct Wraps {
        #[source]
        source: Embeds,
    }

    fn io() -> std::io::Error {
        std::io::Error::from_raw_os_error(libc::EISDIR)
    }

    #[test]
    fn an_embedded_source_is_said_once() {
        let e = Embeds {
            path: "calib/".into(),
            source: io(),
        };
        let text = render_chain(&e);
        assert_eq!(text, format!("calib/: {}", io()));
        let wrapped = Wraps { source: e };
        assert_eq!(
            render_chain(&wrapped),
            format!("reading the rig: calib/: {}", io())
        );
    }

    #[test]
    fn causes_not_embedded_are_all_said() {
        let e = anyhow::Error::new(io())
            .context("opening calib/rig.toml")
            .context("loading the rig");
        assert_eq!(
            render_chain(e.as_ref()),
            format!("loading the rig: opening calib/rig.toml: {}", io())
        );
    }
}
