//! Any bytes given to the episode reader produce a sample set or an error, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    if let Ok(episode) = chained_policy::dataset::read_episode_bytes(Path::new("fuzz.mcap"), data) {
        let _ = episode.samples(chained_policy::dataset::SEGMENT_LENGTH);
    }
});
