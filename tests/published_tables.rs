//! Every results table the README (and docs/tasks.md, docs/unsure.md) publishes is rebuilt by `fql report` from the repository's own small logs
//! (`benches/results/`): each table follows a `<!-- rebuilt by: fql report RUN_DIR... -->` line naming its
//! runs, and every row under it must be a row `fql report` prints for them, while every row of the report's
//! Step / Seed / Final table must be under it (none left out). So a number in the README that no committed
//! log gives, or a run that was left out of a table, fails here.

mod common;

use std::path::{Path, PathBuf};

const MARKER: &str = "<!-- rebuilt by: fql report ";

/// `pattern` matched against `name`, `*` for any run of characters and `?` for one.
fn matches(pattern: &[u8], name: &[u8]) -> bool {
    match (pattern.first(), name.first()) {
        (None, None) => true,
        (Some(b'*'), _) => matches(&pattern[1..], name) || (!name.is_empty() && matches(pattern, &name[1..])),
        (Some(b'?'), Some(_)) => matches(&pattern[1..], &name[1..]),
        (Some(p), Some(n)) if p == n => matches(&pattern[1..], &name[1..]),
        _ => false,
    }
}

/// A run directory argument with wildcards in its last component, expanded in name order (as a shell does);
/// one without, as it is.
fn expand(arg: &str) -> Vec<PathBuf> {
    let path = common::repo().join(arg);
    let last = path.file_name().unwrap().to_string_lossy().into_owned();
    if !last.contains(['*', '?']) {
        return vec![path];
    }
    let dir = path.parent().unwrap();
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok())
        .filter(|e| matches(last.as_bytes(), e.file_name().to_string_lossy().as_bytes()))
        .map(|e| e.path())
        .collect();
    found.sort();
    assert!(!found.is_empty(), "{arg} matches no run");
    found
}

/// The table rows under the marker at line `at`: the `|` lines that follow, across single blank lines.
fn block(lines: &[&str], at: usize) -> Vec<String> {
    let mut rows = Vec::new();
    let mut i = at + 1;
    while i < lines.len() {
        let l = lines[i].trim_end();
        if l.starts_with('|') {
            rows.push(l.to_string());
        } else if !(l.is_empty() && lines.get(i + 1).is_some_and(|n| n.starts_with('|'))) {
            break;
        }
        i += 1;
    }
    rows
}

fn check(doc: &Path) -> usize {
    let text = std::fs::read_to_string(doc).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let mut tables = 0;
    for (at, line) in lines.iter().enumerate() {
        let Some(args) = line.trim().strip_prefix(MARKER).and_then(|r| r.strip_suffix("-->")) else { continue };
        // A flag (`--unsure`) is passed on as it is; every other word is a run (or a study output) to expand.
        let runs: Vec<PathBuf> = args.split_whitespace().flat_map(|a| if a.starts_with("--") { vec![PathBuf::from(a)] } else { expand(a) }).collect();
        let out_dir = tempfile::tempdir().unwrap();
        let mut command = common::fql();
        command.arg("report").args(&runs);
        if !args.contains("--unsure") {
            command.arg("--out").arg(out_dir.path());
        }
        let o = command.output().unwrap();
        assert!(o.status.success(), "fql report {args}: {}", String::from_utf8_lossy(&o.stderr));
        let report = String::from_utf8_lossy(&o.stdout);
        let printed: Vec<&str> = report.lines().map(str::trim_end).collect();
        let rows = block(&lines, at);
        assert!(rows.len() > 2, "{}:{}: no table under the marker", doc.display(), at + 1);
        for row in &rows {
            assert!(printed.contains(&row.as_str()), "{}:{}: `fql report {args}` does not print\n{row}\nbut:\n{report}", doc.display(), at + 1);
        }
        // The report's first table (Step / Seed / Final; with --unsure, the scores against the norm): none of
        // its rows may be left out.
        for row in printed.iter().take_while(|l| l.starts_with('|')) {
            assert!(rows.iter().any(|r| r == row), "{}:{}: the table leaves out\n{row}", doc.display(), at + 1);
        }
        tables += 1;
    }
    tables
}

#[test]
fn every_table_the_readme_publishes_rebuilds_from_the_committed_logs() {
    let readme = common::repo().join("README.md");
    assert!(check(&readme) >= 5, "the README's five task tables each carry their command");
    // Our own robots' tables (docs/tasks.md) too.
    assert!(check(&common::repo().join("docs/tasks.md")) >= 3, "docs/tasks.md's Reach3-v0, Trotter-v0 and Trotter-v1 tables carry their commands");
    // The unsure scores' study (docs/unsure.md): Hopper-v4, HalfCheetah-v4, and randomised against plain.
    assert!(check(&common::repo().join("docs/unsure.md")) >= 3, "docs/unsure.md's three tables carry their command");
}

#[test]
fn the_wildcards_match_as_a_shell_does() {
    assert!(matches(b"Hopper-v4-*-s?", b"Hopper-v4-fql-s0"));
    assert!(!matches(b"Hopper-v4-*-s?", b"Hopper-v4-fql-s10"));
    assert!(matches(b"*", b""));
    assert!(!matches(b"Ant-v4-td3-s?", b"Ant-v4-sac-s0"));
}
