//! `kiln scene`: scene utilities.

use anyhow::{Context, Result};
use clap::Subcommand;
use kiln::scene::{demo, gltf_export};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum SceneCommand {
    /// Write a demo scene as GLB.
    Export {
        /// The demo scene.
        #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(demo::DEMO_NAMES))]
        demo: String,
        /// Size parameter (warehouse bays per side, 1..200; furnace radius in m; office rooms, 2..64).
        #[arg(long, value_parser = crate::args::positive_f32)]
        size: Option<f32>,
        /// Output .glb path.
        out: PathBuf,
    },
}

pub fn run(command: SceneCommand) -> Result<i32> {
    match command {
        SceneCommand::Export { demo: d, size, out } => {
            let scene = demo::build(&d, size)?;
            let bytes = gltf_export::to_glb(scene.current()).map_err(anyhow::Error::msg)?;
            std::fs::write(&out, bytes).with_context(|| format!("writing {}", out.display()))?;
            eprintln!(
                "wrote {} ({} triangles, {} lights)",
                out.display(),
                scene.current().triangle_count(),
                scene.current().lights.len()
            );
            Ok(0)
        }
    }
}
