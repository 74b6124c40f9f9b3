//! Where the artifacts live (relative to the working directory, as the README's commands run)
//! and how a scene is named. Clap defaults are `&'static str`, so the roots are strings.

/// Freedoom exports (`data/<scene>/`).
pub const DATA_DIR: &str = "data";
/// Place indexes (`index/<scene>/`).
pub const INDEX_DIR: &str = "index";
/// ROS static maps (`static-maps/<scene>/map.yaml`).
pub const STATIC_MAPS_DIR: &str = "static-maps";
/// Evaluation reports (`reports/<name>/`).
pub const REPORTS_DIR: &str = "reports";

/// The embedded default map, and its scene name.
pub const DEFAULT_WAD: &str = "freedoom2";
pub const DEFAULT_MAP: &str = "MAP01";
pub const DEFAULT_SCENE: &str = "freedoom2-map01";
/// The default scene's index and static map, as `vloc demo` leaves them.
pub const DEFAULT_INDEX: &str = "index/freedoom2-map01";
pub const DEFAULT_STATIC_MAP: &str = "static-maps/freedoom2-map01/map.yaml";

/// The scene name of a WAD map: `freedoom2` `MAP01` -> `freedoom2-map01` (lower case; path
/// separators and dots replaced, so the name is one path component).
pub fn scene_name(wad: &str, map: &str) -> String {
    format!("{wad}-{map}").to_lowercase().replace(['/', '\\', '.'], "_")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_paths_are_the_default_scene_s() {
        assert_eq!(scene_name(DEFAULT_WAD, DEFAULT_MAP), DEFAULT_SCENE);
        assert_eq!(DEFAULT_INDEX, format!("{INDEX_DIR}/{DEFAULT_SCENE}"));
        assert_eq!(DEFAULT_STATIC_MAP, format!("{STATIC_MAPS_DIR}/{DEFAULT_SCENE}/map.yaml"));
        assert_eq!(scene_name("my.wad", "E1/M1"), "my_wad-e1_m1");
    }
}
