//! `octorm import-reference`: a checkpoint of the reference's agent, as its `train.py` saves it
//! (`tests/data/parity/reference_agent_catch.safetensors`: `agents/vector` built by its own
//! classes at the toy game's sizes by `scripts/reference/make_goldens.py --state-dict`, converted
//! by `pth_to_safetensors.py`), becomes a run that `octorm eval` plays, with the reference's
//! weights exactly; a model it does not fit is refused with both names.

mod common;

use burn::tensor::Device;
use octorm::reference::{self, ReferenceTensors};
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/parity/reference_agent_catch.safetensors")
}

/// The toy game at the fixture's sizes: objects only (the reference's `agents/vector`), 4 x 4
/// object latents, the tiny test model otherwise.
fn args<'a>(out: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut a = vec![
        "import-reference",
        "--config",
        "toy/catch.toml",
        "--out",
        out,
    ];
    a.extend_from_slice(common::TINY_TOY);
    a.extend_from_slice(&[
        "--set",
        "world_model.modules=\"objects\"",
        "--set",
        "world_model.object_categoricals=4",
        "--set",
        "world_model.object_classes=4",
    ]);
    a.extend_from_slice(extra);
    a
}

/// Writes float tensors as safetensors (the format's header and little-endian data).
fn write_safetensors(path: &Path, t: &ReferenceTensors) {
    let mut header = serde_json::Map::new();
    let mut data = Vec::new();
    for (name, (shape, values)) in &t.tensors {
        let start = data.len();
        data.extend(values.iter().flat_map(|v| v.to_le_bytes()));
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": "F32", "shape": shape, "data_offsets": [start, data.len()]}),
        );
    }
    let mut json = serde_json::to_vec(&header).unwrap();
    while !json.len().is_multiple_of(8) {
        json.push(b' ');
    }
    let mut bytes = (json.len() as u64).to_le_bytes().to_vec();
    bytes.extend(json);
    bytes.extend(data);
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn a_reference_checkpoint_becomes_a_run_that_eval_plays_with_its_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("imported");
    let fixture = fixture();
    let mut a = args(out.to_str().unwrap(), &[]);
    a.extend_from_slice(&["--reference", fixture.to_str().unwrap()]);
    let r = common::octorm(&a);
    assert_eq!(r.code, 0, "{}{}", r.stdout, r.stderr);
    assert!(
        r.stdout.contains("octorm eval --checkpoint"),
        "{}",
        r.stdout
    );

    // The checkpoint holds the reference's tensors, through the name map, bit for bit.
    let ckpt = octorm::train::checkpoint::resolve(&out).unwrap();
    let meta = octorm::train::checkpoint::load_meta(&ckpt).unwrap();
    let device = Device::flex();
    let src = ReferenceTensors::read(&fixture).unwrap();
    let mut wm = meta.world_model.init(&device);
    octorm::train::checkpoint::load_weights(&mut wm, &ckpt.join("world_model.safetensors"))
        .unwrap();
    let want = reference::world_model_tensors(&wm, &src).unwrap();
    assert_eq!(reference::module_tensors(&wm), want);
    let mut agent = octorm::agent::Agent::new(meta.agent.clone(), &device);
    octorm::train::checkpoint::load_weights(&mut agent.nets, &ckpt.join("agent.safetensors"))
        .unwrap();
    let want = reference::agent_tensors(&agent.nets, &meta.agent, &meta.world_model, &src).unwrap();
    assert_eq!(reference::module_tensors(&agent.nets), want);

    let r = common::octorm(&[
        "eval",
        "--checkpoint",
        out.to_str().unwrap(),
        "--episodes",
        "1",
    ]);
    assert_eq!(r.code, 0, "{}{}", r.stdout, r.stderr);
    assert!(r.stdout.contains("mean return"), "{}", r.stdout);

    // The run directory is not written over.
    let mut a = args(out.to_str().unwrap(), &[]);
    a.extend_from_slice(&["--reference", fixture.to_str().unwrap()]);
    let r = common::octorm(&a);
    assert_ne!(r.code, 0);
    assert!(r.stderr.contains("already holds a run"), "{}", r.stderr);
}

#[test]
fn tensors_that_do_not_fit_are_refused_naming_both_sides() {
    let tmp = tempfile::tempdir().unwrap();
    let fixture = fixture();
    let f = fixture.to_str().unwrap();
    let run = |name: &str, extra: &[&str], files: &[&str]| {
        let out = tmp.path().join(name);
        let mut a = args(out.to_str().unwrap(), extra);
        a.extend_from_slice(files);
        let r = common::octorm(&a);
        assert_ne!(r.code, 0, "{name}: {}", r.stdout);
        assert!(!out.exists(), "{name}: nothing is written");
        r.stderr
    };

    // Another width: the first tensor that differs, with both names and shapes.
    let err = run(
        "wide",
        &["--set", "world_model.object_hidden=48"],
        &["--reference", f],
    );
    assert!(err.contains("world_model.encoder.mlp.0.weight"), "{err}");
    assert!(
        err.contains("object_vae.encoder.layers.0.linear.weight"),
        "{err}"
    );
    assert!(err.contains("[32, 72] where"), "{err}");
    assert!(err.contains("needs [48, 72]"), "{err}");

    // One transformer layer: the reference's second one has no place.
    let err = run(
        "shallow",
        &["--set", "world_model.num_layers=1"],
        &["--reference", f],
    );
    assert!(
        err.contains("world_model.storm_transformer.layer_stack.2"),
        "{err}"
    );

    // A tensor missing from the file.
    let mut t = ReferenceTensors::read(&fixture).unwrap();
    t.tensors.remove("world_model.reward_decoder.reward_token");
    let missing = tmp.path().join("missing.safetensors");
    write_safetensors(&missing, &t);
    let err = run("missing", &[], &["--reference", missing.to_str().unwrap()]);
    assert!(
        err.contains("world_model.reward_decoder.reward_token"),
        "{err}"
    );
    assert!(err.contains("reward_head.query"), "{err}");
    assert!(err.contains("missing"), "{err}");

    // The world model and the actor-critic apart, under their own names.
    let mut whole = ReferenceTensors::read(&fixture).unwrap();
    let split = |prefix: &str| {
        let mut part = ReferenceTensors::default();
        for (n, v) in &whole.tensors {
            if let Some(rest) = n.strip_prefix(prefix) {
                part.tensors.insert(rest.to_string(), v.clone());
            }
        }
        part
    };
    let (wm_file, ac_file) = (
        tmp.path().join("wm.safetensors"),
        tmp.path().join("ac.safetensors"),
    );
    write_safetensors(&wm_file, &split("world_model."));
    write_safetensors(&ac_file, &split("actor_critic."));
    let out = tmp.path().join("parts");
    let mut a = args(out.to_str().unwrap(), &[]);
    a.extend_from_slice(&[
        "--world-model",
        wm_file.to_str().unwrap(),
        "--agent",
        ac_file.to_str().unwrap(),
    ]);
    let r = common::octorm(&a);
    assert_eq!(r.code, 0, "{}{}", r.stdout, r.stderr);

    // Not a whole agent: a tensor outside the two parts.
    whole
        .tensors
        .insert("optimizer.step".into(), (vec![1], vec![0.0]));
    let odd = tmp.path().join("odd.safetensors");
    write_safetensors(&odd, &whole);
    let err = run("odd", &[], &["--reference", odd.to_str().unwrap()]);
    assert!(err.contains("optimizer.step"), "{err}");
    let err = run("absent", &[], &["--reference", "no/such.safetensors"]);
    assert!(err.contains("no such file"), "{err}");
}
