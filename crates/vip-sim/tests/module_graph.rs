//! The modules of vip-sim use each other without a cycle: each one can be read (and tested)
//! knowing only those below it. A `crate::MODULE` path in code (not in comments) is an edge.

use std::collections::BTreeMap;
use std::path::Path;

/// Module name → the modules its code names, from `src/*.rs`.
fn module_graph() -> BTreeMap<String, Vec<String>> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = BTreeMap::new();
    for entry in std::fs::read_dir(&src).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_stem().unwrap().to_string_lossy().into_owned();
        if path.extension().is_some_and(|e| e == "rs") && name != "lib" {
            files.insert(name, std::fs::read_to_string(&path).unwrap());
        }
    }
    let mut graph = BTreeMap::new();
    for (name, text) in &files {
        let mut uses: Vec<String> = Vec::new();
        for line in text.lines().filter(|l| !l.trim_start().starts_with("//")) {
            for (at, _) in line.match_indices("crate::") {
                let rest = &line[at + "crate::".len()..];
                assert!(
                    !rest.starts_with('{'),
                    "{name}.rs: write one `use crate::MODULE::…` per module: {line}"
                );
                let ident: String =
                    rest.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
                if files.contains_key(&ident) && ident != *name && !uses.contains(&ident) {
                    uses.push(ident);
                }
            }
        }
        graph.insert(name.clone(), uses);
    }
    graph
}

/// A cycle through `node`, if the depth-first walk from it finds one.
fn find_cycle(
    graph: &BTreeMap<String, Vec<String>>,
    node: &str,
    path: &mut Vec<String>,
    done: &mut Vec<String>,
) -> Option<Vec<String>> {
    if let Some(at) = path.iter().position(|p| p == node) {
        let mut cycle = path[at..].to_vec();
        cycle.push(node.to_string());
        return Some(cycle);
    }
    if done.iter().any(|d| d == node) {
        return None;
    }
    path.push(node.to_string());
    for next in &graph[node] {
        if let Some(c) = find_cycle(graph, next, path, done) {
            return Some(c);
        }
    }
    path.pop();
    done.push(node.to_string());
    None
}

#[test]
fn the_modules_form_a_dag() {
    let graph = module_graph();
    assert!(graph.len() > 10, "read the modules: {graph:?}");
    assert!(graph["env"].contains(&"mjcf".to_string()), "edges are found: {graph:?}");
    let mut done = Vec::new();
    for node in graph.keys() {
        if let Some(cycle) = find_cycle(&graph, node, &mut Vec::new(), &mut done) {
            panic!("module cycle: {}", cycle.join(" → "));
        }
    }
}

#[test]
fn the_scene_numbers_depend_on_nothing() {
    let graph = module_graph();
    for leaf in ["robot", "scene", "error", "perturb"] {
        assert!(graph[leaf].is_empty(), "{leaf} uses {:?}", graph[leaf]);
    }
}
