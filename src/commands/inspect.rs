use std::path::PathBuf;

use anyhow::Result;
use candle_core::Device;
use legible::nets::checkpoint::{ModelFile, Weights};
use legible::nets::infer::inline_toml;
use legible::onnx::OnnxModel;
use legible::policy::QNetwork;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The model: ONNX (its graph), or weights (safetensors, a torch.save
    /// state dict, CleanRL's .cleanrl_model, a stable-baselines3 .zip: the
    /// inferred architecture, spaces and the set file entry).
    model: PathBuf,
    /// Also list the compiled plan's kernels (after folding and fusion).
    #[arg(long)]
    plan: bool,
}

pub fn run(args: Args, device: &Device) -> Result<()> {
    match ModelFile::of(&args.model)? {
        ModelFile::Onnx => onnx(args, device),
        kind => weights(args, kind, device),
    }
}

/// A weights file: what it is, the architecture inferred, the set entry.
fn weights(args: Args, kind: ModelFile, device: &Device) -> Result<()> {
    let path = &args.model;
    let w = Weights::read(path, kind)?;
    println!("model:        {}", path.display());
    println!("file:         {}", w.source);
    if let Some(i) = &w.sb3 {
        println!("algorithm:    {}", i.algorithm.name());
        println!(
            "observations: Box {:?} {}{}",
            i.observation_shape,
            i.observation_dtype,
            if i.scale_images {
                " (images, divided by 255 before the network)"
            } else {
                ""
            }
        );
        println!("actions:      Discrete({})", i.actions);
        if let Some(a) = &i.net_arch {
            println!("net_arch:     {a:?}");
        }
    }
    let shapes = w.shapes();
    let parameters: usize = shapes.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
    println!("tensors:      {} ({parameters} parameters)", shapes.len());
    for (name, shape) in &shapes {
        println!("  {name:<40} {shape:?}");
    }
    for note in &w.notes {
        println!("note:         {note}");
    }
    let inferred = match w.infer(path) {
        Ok(i) => i,
        Err(e) => {
            println!("architecture: not inferred");
            return Err(e.into());
        }
    };
    println!("recognised:   {}", inferred.recognised);
    for note in &inferred.notes {
        println!("assumed:      {note}");
    }
    let net = w.build(path, Some(&inferred.spec), device)?;
    println!("input:        {}", net.input());
    println!("output:       [N, {}]", inferred.spec.actions());
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "policy".into());
    let name = name.strip_suffix(".cleanrl").unwrap_or(&name);
    println!("set file entry (the arch is what legible infers; write it to override):");
    println!("  [[policy]]");
    println!("  name = {:?}", name);
    println!("  model = {:?}", path.display().to_string());
    println!("  arch = {}", inline_toml(&inferred.spec));
    Ok(())
}

fn onnx(args: Args, device: &Device) -> Result<()> {
    let (info, plan) = OnnxModel::inspect(&args.model, device)?;
    println!("model:      {}", info.path.display());
    if !info.producer.is_empty() {
        println!("producer:   {}", info.producer);
    }
    let opsets: Vec<String> = info
        .opsets
        .iter()
        .map(|(d, v)| format!("{} {v}", if d.is_empty() { "ai.onnx" } else { d }))
        .collect();
    println!("opset:      {}", opsets.join(", "));
    println!("ir_version: {}", info.ir_version);
    if let Some(b) = &info.batch_dim_name {
        println!("batch dim:  '{b}' (shown as N)");
    }
    println!("inputs:");
    for i in &info.inputs {
        println!("  {:<16} {:?} {}", i.name, i.dtype, i.shape_string());
    }
    println!("outputs:");
    for o in &info.outputs {
        if o.shape.is_some() {
            println!("  {:<16} {:?} {}", o.name, o.dtype, o.shape_string());
        } else {
            println!("  {:<16} (not planned)", o.name);
        }
    }
    println!("parameters: {}", info.parameter_count);
    if info.widened {
        println!("precision:  the file's float16/bfloat16 values are computed in f32 (f16 inputs accepted)");
    }
    println!("ops:");
    for (op, n) in &info.op_histogram {
        println!("  {op:<20} {n}");
    }
    if !info.unsupported.is_empty() {
        println!("unsupported ({}):", info.unsupported.len());
        for u in &info.unsupported {
            println!("  {u}");
        }
    }
    match plan {
        Ok(p) => {
            let labels = p.step_labels();
            println!("plan:       {} kernel steps", labels.len());
            if args.plan {
                println!("engine:     {}", legible::engine::summary());
                for (i, l) in labels.iter().enumerate() {
                    println!("  {i:>3} {l}");
                }
            }
            Ok(())
        }
        Err(e) => {
            println!("plan:       cannot be built");
            Err(e.into())
        }
    }
}
