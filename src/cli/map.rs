//! `vloc map`: static-map utilities.

use std::path::PathBuf;

#[derive(Debug, clap::Subcommand)]
pub enum MapCmd {
    /// Convert an MRPT occupancy grid (`.gridmap` or `.gridmap.gz`, e.g. the maps Debian's
    /// mrpt-common ships) into a ROS map_server map (`map.yaml` + `map.pgm`).
    ImportMrpt(ImportMrptArgs),
}

#[derive(Debug, clap::Args)]
pub struct ImportMrptArgs {
    /// The MRPT grid map file.
    #[arg(long)]
    pub input: PathBuf,
    /// Output directory (created; map.yaml and map.pgm are written there).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(c: MapCmd) -> anyhow::Result<()> {
    match c {
        MapCmd::ImportMrpt(a) => {
            let grid = crate::map::mrpt::read_gridmap(&a.input)?;
            let yaml = grid.write_ros(&a.out)?;
            let map = crate::map::StaticMap::load(&yaml)?;
            let free = map.data.iter().filter(|&&v| v == 0).count();
            let occupied = map.data.iter().filter(|&&v| v == 100).count();
            println!(
                "{}: {} x {} cells at {} m, {free} free, {occupied} occupied, {} unknown",
                yaml.display(),
                map.width,
                map.height,
                map.meta.resolution,
                map.data.len() - free - occupied
            );
            Ok(())
        }
    }
}
