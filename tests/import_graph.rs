//! No two files of `src/` import each other, directly or round a longer loop: a circle means
//! neither file can be read, tested or moved without the other (STYLE.md: `cli` and `commands`
//! importing each other was the example).
//!
//! Text analysis with std alone, so it runs in milliseconds and needs no parser crate. Each file
//! is a module (`src/a/b.rs` and `src/a/b/mod.rs` are `a::b`, `src/lib.rs` the crate root;
//! `src/main.rs`, the binary, is left out). Comments, strings and test code (`mod tests { .. }`
//! and items under `#[cfg(test)]`) are dropped; then every path in a `use` or in the code that
//! starts with `crate::`, `super::`, `self::`, a child module's name or a module a `use` brought
//! in by name points at the deepest module along it that has a file of its own (an item defined
//! or re-exported in a `mod.rs` points at that `mod.rs`). `mod` declarations are not
//! dependencies: a parent declaring its children is how Rust finds them.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

#[derive(Debug, Clone, PartialEq, Eq)]
enum Tok {
    Ident(String),
    /// `::`
    Sep,
    Punct(char),
}

fn is_ident_start(c: char) -> bool {
    c.is_alphabetic() || c == '_'
}

fn is_ident_char(c: char) -> bool {
    c.is_alphanumeric() || c == '_'
}

/// The end of the string literal whose opening quote is at `i`.
fn skip_string(c: &[char], mut i: usize) -> usize {
    i += 1;
    while i < c.len() {
        match c[i] {
            '\\' => i += 2,
            '"' => return i + 1,
            _ => i += 1,
        }
    }
    i
}

/// The end of the raw string whose `r` is at `i`, or `None` where `r` starts no raw string.
fn skip_raw_string(c: &[char], i: usize) -> Option<usize> {
    let mut k = i + 1;
    let mut hashes = 0;
    while c.get(k) == Some(&'#') {
        hashes += 1;
        k += 1;
    }
    if c.get(k) != Some(&'"') {
        return None;
    }
    k += 1;
    while k < c.len() {
        if c[k] == '"' && (1..=hashes).all(|h| c.get(k + h) == Some(&'#')) {
            return Some(k + 1 + hashes);
        }
        k += 1;
    }
    Some(k)
}

/// Identifiers, `::` and single punctuation; comments, literals and whitespace dropped.
fn lex(src: &str) -> Vec<Tok> {
    let c: Vec<char> = src.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < c.len() {
        let ch = c[i];
        let next = c.get(i + 1).copied();
        if ch.is_whitespace() {
            i += 1;
        } else if ch == '/' && next == Some('/') {
            while i < c.len() && c[i] != '\n' {
                i += 1;
            }
        } else if ch == '/' && next == Some('*') {
            let mut depth = 0;
            while i < c.len() {
                if c[i] == '/' && c.get(i + 1) == Some(&'*') {
                    depth += 1;
                    i += 2;
                } else if c[i] == '*' && c.get(i + 1) == Some(&'/') {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    i += 1;
                }
            }
        } else if ch == '"' {
            i = skip_string(&c, i);
        } else if ch == '\'' {
            // A char literal, or a lifetime (whose name then lexes as an identifier).
            if next == Some('\\') {
                // Past the quote, the backslash and the escaped character.
                i += 3;
                while i < c.len() && c[i] != '\'' {
                    i += 1;
                }
                i += 1;
            } else if c.get(i + 2) == Some(&'\'') {
                i += 3;
            } else {
                i += 1;
            }
        } else if is_ident_start(ch) {
            // Literals with a prefix: r"..", r#".."#, b"..", br"..", c"..", b'.'.
            let r = if (ch == 'b' || ch == 'c') && next == Some('r') {
                Some(i + 1)
            } else if ch == 'r' {
                Some(i)
            } else {
                None
            };
            if let Some(end) = r.and_then(|r| skip_raw_string(&c, r)) {
                i = end;
                continue;
            }
            if (ch == 'b' || ch == 'c') && next == Some('"') {
                i = skip_string(&c, i + 1);
                continue;
            }
            if ch == 'b' && next == Some('\'') {
                i += 1;
                continue;
            }
            if ch == 'r' && next == Some('#') && c.get(i + 2).is_some_and(|&n| is_ident_start(n)) {
                i += 2;
            }
            let start = i;
            while i < c.len() && is_ident_char(c[i]) {
                i += 1;
            }
            out.push(Tok::Ident(c[start..i].iter().collect()));
        } else if ch.is_ascii_digit() {
            while i < c.len() && is_ident_char(c[i]) {
                i += 1;
            }
        } else if ch == ':' && next == Some(':') {
            out.push(Tok::Sep);
            i += 2;
        } else {
            out.push(Tok::Punct(ch));
            i += 1;
        }
    }
    out
}

fn ident(t: &[Tok], i: usize) -> Option<&str> {
    match t.get(i) {
        Some(Tok::Ident(s)) => Some(s),
        _ => None,
    }
}

fn punct(t: &[Tok], i: usize, p: char) -> bool {
    t.get(i) == Some(&Tok::Punct(p))
}

/// Whether `#[cfg(test)]` starts at `i`.
fn is_cfg_test(t: &[Tok], i: usize) -> bool {
    punct(t, i, '#')
        && punct(t, i + 1, '[')
        && ident(t, i + 2) == Some("cfg")
        && punct(t, i + 3, '(')
        && ident(t, i + 4) == Some("test")
        && punct(t, i + 5, ')')
        && punct(t, i + 6, ']')
}

/// The end of the item (or statement) starting at `i`: past its `;` or its closing brace, or
/// before the brace that closes what encloses it.
fn skip_item(t: &[Tok], mut i: usize) -> usize {
    let mut depth = 0i32;
    while i < t.len() {
        match &t[i] {
            Tok::Punct('{' | '(' | '[') => depth += 1,
            Tok::Punct(p @ ('}' | ')' | ']')) => {
                if depth == 0 {
                    return i;
                }
                depth -= 1;
                if depth == 0 && *p == '}' {
                    return i + 1;
                }
            }
            Tok::Punct(';') if depth == 0 => return i + 1,
            _ => {}
        }
        i += 1;
    }
    i
}

/// Past the `]` that closes the `[` at `i`.
fn skip_brackets(t: &[Tok], mut i: usize) -> usize {
    let mut depth = 0;
    while i < t.len() {
        match t[i] {
            Tok::Punct('[') => depth += 1,
            Tok::Punct(']') => {
                depth -= 1;
                if depth == 0 {
                    return i + 1;
                }
            }
            _ => {}
        }
        i += 1;
    }
    i
}

/// One path a `use` names: its segments, and the name it brings into scope.
struct UsePath {
    segments: Vec<String>,
    name: Option<String>,
}

/// Parses the use tree at `i` under `prefix`; returns where it ends.
fn use_tree(t: &[Tok], mut i: usize, prefix: Vec<String>, out: &mut Vec<UsePath>) -> usize {
    let mut segments = prefix;
    loop {
        match t.get(i) {
            Some(Tok::Ident(s)) => {
                // `a::{self, b}` names `a` itself.
                if s != "self" || segments.is_empty() {
                    segments.push(s.clone());
                }
                i += 1;
                if t.get(i) == Some(&Tok::Sep) {
                    i += 1;
                    continue;
                }
                let mut name = segments.last().cloned();
                if ident(t, i) == Some("as") {
                    name = ident(t, i + 1).map(str::to_string);
                    i += 2;
                }
                out.push(UsePath { segments, name });
                return i;
            }
            Some(Tok::Punct('*')) => {
                segments.push("*".into());
                out.push(UsePath {
                    segments,
                    name: None,
                });
                return i + 1;
            }
            Some(Tok::Punct('{')) => {
                i += 1;
                while i < t.len() && !punct(t, i, '}') {
                    let end = use_tree(t, i, segments.clone(), out);
                    i = if end == i { i + 1 } else { end };
                    if punct(t, i, ',') {
                        i += 1;
                    }
                }
                return i + 1;
            }
            // `use ::name`: another crate.
            Some(Tok::Sep) => {
                segments.push(String::new());
                i += 1;
            }
            _ => return i,
        }
    }
}

/// The module `segments` name, seen from module `current`; `None` where they name no module
/// of this crate (std, another crate, a local item).
fn resolve(
    current: &[String],
    segments: &[String],
    aliases: &BTreeMap<String, Vec<String>>,
    modules: &BTreeMap<Vec<String>, usize>,
) -> Option<Vec<String>> {
    let first = segments.first()?;
    let (mut base, rest) = match first.as_str() {
        "crate" => (Vec::new(), &segments[1..]),
        "self" => (current.to_vec(), &segments[1..]),
        "super" => {
            let mut base = current.to_vec();
            let ups = segments.iter().take_while(|s| *s == "super").count();
            for _ in 0..ups {
                base.pop()?;
            }
            (base, &segments[ups..])
        }
        name => {
            let mut child = current.to_vec();
            child.push(name.to_string());
            if modules.contains_key(&child) {
                (child, &segments[1..])
            } else {
                (aliases.get(name)?.clone(), &segments[1..])
            }
        }
    };
    base.extend(rest.iter().filter(|s| *s != "*").cloned());
    Some(base)
}

/// The file of the deepest module along `path`.
fn file_of(path: &[String], modules: &BTreeMap<Vec<String>, usize>) -> Option<usize> {
    (0..=path.len())
        .rev()
        .find_map(|n| modules.get(&path[..n]).copied())
}

/// `(file, path as written)` for every dependency of the file `toks` lexes, in module `module`.
fn dependencies(
    toks: &[Tok],
    module: &[String],
    modules: &BTreeMap<Vec<String>, usize>,
) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut aliases: BTreeMap<String, Vec<String>> = BTreeMap::new();
    // Inline modules (`mod name { .. }`) open here, with the brace depth inside each.
    let mut inline: Vec<(String, i32)> = Vec::new();
    let mut depth = 0i32;
    let mut i = 0;
    while i < toks.len() {
        if is_cfg_test(toks, i) {
            // The item's other attributes, then the item.
            let mut j = i + 7;
            while punct(toks, j, '#') && punct(toks, j + 1, '[') {
                j = skip_brackets(toks, j + 1);
            }
            i = skip_item(toks, j);
            continue;
        }
        if ident(toks, i) == Some("mod") && punct(toks, i + 2, '{') {
            let name = ident(toks, i + 1).unwrap_or_default();
            if name == "tests" {
                i = skip_item(toks, i);
                continue;
            }
            depth += 1;
            inline.push((name.to_string(), depth));
            i += 3;
            continue;
        }
        let mut current = module.to_vec();
        current.extend(inline.iter().map(|(n, _)| n.clone()));
        match &toks[i] {
            Tok::Punct('{') => depth += 1,
            Tok::Punct('}') => {
                if inline.last().is_some_and(|(_, d)| *d == depth) {
                    inline.pop();
                }
                depth -= 1;
            }
            Tok::Ident(s) if s == "use" => {
                let mut paths = Vec::new();
                let end = use_tree(toks, i + 1, Vec::new(), &mut paths);
                for p in paths {
                    let Some(target) = resolve(&current, &p.segments, &aliases, modules) else {
                        continue;
                    };
                    if let Some(f) = file_of(&target, modules) {
                        out.push((f, p.segments.join("::")));
                    }
                    if let Some(name) = p.name
                        && modules.contains_key(&target)
                    {
                        aliases.insert(name, target);
                    }
                }
                i = end.max(i + 1);
                continue;
            }
            Tok::Ident(first)
                if toks.get(i + 1) == Some(&Tok::Sep) && (i == 0 || toks[i - 1] != Tok::Sep) =>
            {
                let mut segments = vec![first.clone()];
                let mut j = i + 1;
                while toks.get(j) == Some(&Tok::Sep)
                    && let Some(s) = ident(toks, j + 1)
                {
                    segments.push(s.to_string());
                    j += 2;
                }
                if let Some(f) = resolve(&current, &segments, &aliases, modules)
                    .and_then(|target| file_of(&target, modules))
                {
                    out.push((f, segments.join("::")));
                }
                i = j;
                continue;
            }
            _ => {}
        }
        i += 1;
    }
    out
}

/// The module a file under `src/` is (`a/b.rs`, `a/b/mod.rs` -> `a::b`; `lib.rs` -> the root);
/// `None` for the binary.
fn module_of(rel: &str) -> Option<Vec<String>> {
    if rel == "main.rs" {
        return None;
    }
    let stem = rel.strip_suffix(".rs")?;
    let mut parts: Vec<String> = stem.split('/').map(str::to_string).collect();
    if parts.last().is_some_and(|p| p == "mod") || rel == "lib.rs" {
        parts.pop();
    }
    Some(parts)
}

/// Files and who imports whom, with the paths that tie each pair.
struct Graph {
    files: Vec<String>,
    edges: BTreeMap<(usize, usize), BTreeSet<String>>,
}

/// The graph of `sources`: `(path under src/, text)`.
fn build(sources: &[(String, String)]) -> Graph {
    let mut files = Vec::new();
    let mut modules = BTreeMap::new();
    let mut texts = Vec::new();
    for (rel, text) in sources {
        if let Some(m) = module_of(rel) {
            modules.insert(m.clone(), files.len());
            files.push(format!("src/{rel}"));
            texts.push((m, text));
        }
    }
    let mut edges: BTreeMap<(usize, usize), BTreeSet<String>> = BTreeMap::new();
    for (from, (module, text)) in texts.into_iter().enumerate() {
        for (to, name) in dependencies(&lex(text), &module, &modules) {
            if to != from {
                edges.entry((from, to)).or_default().insert(name);
            }
        }
    }
    Graph { files, edges }
}

/// The strongly connected components of more than one file (Tarjan's algorithm), each sorted.
fn circles(g: &Graph) -> Vec<Vec<usize>> {
    struct State<'a> {
        next: &'a [Vec<usize>],
        index: Vec<Option<usize>>,
        low: Vec<usize>,
        on_stack: Vec<bool>,
        stack: Vec<usize>,
        counter: usize,
        out: Vec<Vec<usize>>,
    }
    fn visit(s: &mut State, v: usize) {
        s.index[v] = Some(s.counter);
        s.low[v] = s.counter;
        s.counter += 1;
        s.stack.push(v);
        s.on_stack[v] = true;
        for &w in &s.next[v] {
            match s.index[w] {
                None => {
                    visit(s, w);
                    s.low[v] = s.low[v].min(s.low[w]);
                }
                Some(iw) if s.on_stack[w] => s.low[v] = s.low[v].min(iw),
                Some(_) => {}
            }
        }
        if Some(s.low[v]) == s.index[v] {
            let mut comp = Vec::new();
            loop {
                let w = s.stack.pop().expect("v is on the stack");
                s.on_stack[w] = false;
                comp.push(w);
                if w == v {
                    break;
                }
            }
            if comp.len() > 1 {
                comp.sort();
                s.out.push(comp);
            }
        }
    }
    let n = g.files.len();
    let mut next = vec![Vec::new(); n];
    for &(a, b) in g.edges.keys() {
        next[a].push(b);
    }
    let mut s = State {
        next: &next,
        index: vec![None; n],
        low: vec![0; n],
        on_stack: vec![false; n],
        stack: Vec::new(),
        counter: 0,
        out: Vec::new(),
    };
    for v in 0..n {
        if s.index[v].is_none() {
            visit(&mut s, v);
        }
    }
    let mut out = s.out;
    out.sort();
    out
}

/// Up to `max` simple cycles inside `comp`, each from its lowest file.
fn loops_in(g: &Graph, comp: &[usize], max: usize) -> Vec<Vec<usize>> {
    fn walk(
        g: &Graph,
        comp: &[usize],
        path: &mut Vec<usize>,
        out: &mut Vec<Vec<usize>>,
        max: usize,
    ) {
        let (start, last) = (path[0], *path.last().expect("a path"));
        for &next in comp {
            if out.len() >= max || !g.edges.contains_key(&(last, next)) {
                continue;
            }
            if next == start {
                out.push(path.clone());
            } else if next > start && !path.contains(&next) {
                path.push(next);
                walk(g, comp, path, out, max);
                path.pop();
            }
        }
    }
    let mut out = Vec::new();
    for &start in comp {
        walk(g, comp, &mut vec![start], &mut out, max);
    }
    out
}

/// Every circle: its files, the imports between them with the paths that make each, and the
/// loops they form.
fn report(g: &Graph, found: &[Vec<usize>]) -> String {
    let mut s = format!(
        "{} import circle(s) between the files of src/ (a file's imports must never lead back to it):\n",
        found.len()
    );
    for (n, comp) in found.iter().enumerate() {
        let names: Vec<&str> = comp.iter().map(|&f| g.files[f].as_str()).collect();
        s += &format!("\ncircle {}: {}\n", n + 1, names.join(", "));
        for ((a, b), paths) in &g.edges {
            if comp.contains(a) && comp.contains(b) {
                let paths: Vec<&str> = paths.iter().map(String::as_str).collect();
                s += &format!(
                    "  {} -> {}: {}\n",
                    g.files[*a],
                    g.files[*b],
                    paths.join(", ")
                );
            }
        }
        const MAX: usize = 12;
        let loops = loops_in(g, comp, MAX);
        for l in &loops {
            let mut hops: Vec<&str> = l.iter().map(|&f| g.files[f].as_str()).collect();
            hops.push(hops[0]);
            s += &format!("  loop: {}\n", hops.join(" -> "));
        }
        if loops.len() >= MAX {
            s += "  (more loops not listed)\n";
        }
    }
    s
}

/// Every `.rs` file under `dir`, as `(path relative to root with '/', text)`.
fn read_sources(root: &Path, dir: &Path, out: &mut Vec<(String, String)>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", dir.display()))
        .map(|e| e.expect("a directory entry").path())
        .collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            read_sources(root, &path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            let rel: Vec<String> = path
                .strip_prefix(root)
                .expect("under the root")
                .components()
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect();
            let text = std::fs::read_to_string(&path)
                .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
            out.push((rel.join("/"), text));
        }
    }
}

#[test]
fn no_file_in_src_imports_itself_round_a_circle() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut sources = Vec::new();
    read_sources(&src, &src, &mut sources);
    assert!(sources.iter().any(|(p, _)| p == "lib.rs"), "no src/lib.rs");
    let g = build(&sources);
    let found = circles(&g);
    assert!(found.is_empty(), "{}", report(&g, &found));
}

fn graph(files: &[(&str, &str)]) -> Graph {
    let sources: Vec<(String, String)> = files
        .iter()
        .map(|(p, t)| (p.to_string(), t.to_string()))
        .collect();
    build(&sources)
}

#[test]
fn a_circle_is_reported_with_its_files_and_paths() {
    let g = graph(&[
        ("lib.rs", "pub mod a;\npub mod b;\npub mod c;\n"),
        ("a.rs", "use crate::b::B;\npub struct A;\n"),
        ("b.rs", "pub struct B;\npub fn f(_: crate::c::C) {}\n"),
        ("c.rs", "pub struct C(super::a::A);\n"),
    ]);
    let found = circles(&g);
    assert_eq!(found.len(), 1);
    let text = report(&g, &found);
    assert!(
        text.contains("circle 1: src/a.rs, src/b.rs, src/c.rs"),
        "{text}"
    );
    assert!(text.contains("src/a.rs -> src/b.rs: crate::b::B"), "{text}");
    assert!(text.contains("src/c.rs -> src/a.rs: super::a::A"), "{text}");
    assert!(
        text.contains("loop: src/a.rs -> src/b.rs -> src/c.rs -> src/a.rs"),
        "{text}"
    );
}

#[test]
fn a_parent_and_a_child_that_import_each_other_are_a_circle() {
    let g = graph(&[
        ("lib.rs", "pub mod m;\n"),
        (
            "m/mod.rs",
            "mod child;\nmod other;\npub use child::X;\npub struct Y;\n",
        ),
        (
            "m/child.rs",
            "use super::Y;\nuse super::other::Z;\npub struct X;\n",
        ),
        ("m/other.rs", "pub struct Z;\n"),
    ]);
    let found = circles(&g);
    let text = report(&g, &found);
    assert_eq!(found.len(), 1, "{text}");
    assert!(
        text.contains("src/m/mod.rs -> src/m/child.rs: child::X"),
        "{text}"
    );
    assert!(
        text.contains("src/m/child.rs -> src/m/mod.rs: super::Y"),
        "{text}"
    );
    // An item of a sibling points at the sibling's file, not at the parent's.
    assert!(g.edges.contains_key(&(2, 3)), "{:?}", g.edges);
    assert!(!text.contains("other.rs ->"), "{text}");
}

#[test]
fn a_tree_of_imports_has_no_circle() {
    let g = graph(&[
        (
            "lib.rs",
            "pub mod a;\npub mod b;\npub mod c;\npub fn root() {}\n",
        ),
        // Through an alias a `use` brought in, and a group with `self`.
        (
            "a.rs",
            "use crate::b::{self, B};\nuse crate::c as sea;\npub fn f() { b::g(); sea::h(); crate::root(); }\n",
        ),
        (
            "b.rs",
            r##"
            //! Names in docs and comments are no imports: [`crate::a::f`].
            /* crate::a::f, /* nested */ crate::a::f */
            pub struct B;
            pub fn g() {
                let _ = "crate::a::f and \" crate::a::f";
                let _ = r#"crate::a::f"#;
                let _ = ('"', '\'', b'x', 'c');
            }
            fn h<'a>(x: &'a str) -> &'a str { x }
            #[cfg(test)]
            fn only_in_tests() { crate::a::f(); }
            #[cfg(test)]
            use crate::a::f;
            #[cfg(test)]
            mod tests {
                use super::*;
                use crate::a::f;
            }
            "##,
        ),
        ("c.rs", "pub fn h() {}\nmod tests { use crate::a; }\n"),
    ]);
    let found = circles(&g);
    assert!(found.is_empty(), "{}", report(&g, &found));
    // The alias and the group were followed: a depends on b, c and the root.
    for to in [0, 2, 3] {
        assert!(g.edges.contains_key(&(1, to)), "a -> {to}: {:?}", g.edges);
    }
    // A `mod` declaration is no dependency: the root declares a, which calls the root.
    assert!(!g.edges.contains_key(&(0, 1)), "{:?}", g.edges);
}
