//! The web console served at `/`: one page, its script and its styles, embedded in the binary
//! (the robot is often offline, so nothing is fetched from any other host). The page holds no
//! data and no secret, so it is served without the bearer token; everything it shows it reads
//! from the API, with the token the user gives it.

/// The page itself (`GET /`).
pub const INDEX_HTML: &str = include_str!("console/index.html");

/// The console's other files (`GET /console/{file}`): name, content type, text.
pub const ASSETS: &[(&str, &str, &str)] = &[
    (
        "console.js",
        "text/javascript; charset=utf-8",
        include_str!("console/console.js"),
    ),
    (
        "console.css",
        "text/css; charset=utf-8",
        include_str!("console/console.css"),
    ),
];

/// The page may load only what this daemon serves (scripts, styles, images, fetches):
/// no inline script, nothing from another origin.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; img-src 'self' blob: data:; \
     connect-src 'self'; style-src 'self'; script-src 'self'; object-src 'none'; \
     frame-ancestors 'none'; base-uri 'none'; form-action 'none'";

/// Whether a request path is the console's (public) rather than the API's.
pub fn is_console_path(path: &str) -> bool {
    path == "/" || path.starts_with("/console/")
}

/// The asset named `name`: its content type and text.
pub fn asset(name: &str) -> Option<(&'static str, &'static str)> {
    ASSETS
        .iter()
        .find(|a| a.0 == name)
        .map(|&(_, ty, text)| (ty, text))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_names_only_files_that_are_served_and_nothing_remote() {
        for (name, _, _) in ASSETS {
            assert!(
                INDEX_HTML.contains(&format!("/console/{name}")),
                "index.html does not load {name}"
            );
        }
        for text in std::iter::once(INDEX_HTML).chain(ASSETS.iter().map(|a| a.2)) {
            for remote in ["http://", "https://", "//cdn", "<script>"] {
                assert!(
                    !text.contains(remote),
                    "the console refers to {remote:?}: it must load only its own files"
                );
            }
        }
        assert!(asset("console.js").is_some());
        assert!(asset("../config.toml").is_none());
        assert!(is_console_path("/") && is_console_path("/console/console.js"));
        assert!(!is_console_path("/v1/captures"));
    }
}
