use std::path::PathBuf;

use anyhow::Result;
use candle_core::Device;
use legible::onnx::OnnxModel;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// ONNX model file.
    model: PathBuf,
    /// Also list the compiled plan's kernels (after folding and fusion).
    #[arg(long)]
    plan: bool,
}

pub fn run(args: Args, device: &Device) -> Result<()> {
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
                println!("engine:     {}", legible::engine::machine::summary());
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
