//! Lap timing of the parts of one training step, for `harness bench train`. A `Laps` that
//! is off costs one branch per lap, so the training loop carries it always and only the
//! benchmark turns it on. On the CPU every tensor op has finished when it returns, so a
//! wall-clock lap is the time of the ops between two laps.

use std::time::Instant;

#[derive(Debug, Default)]
pub struct Laps {
    last: Option<Instant>,
    /// (part, seconds), in the order the parts first ran; a part that runs twice adds up.
    pub parts: Vec<(&'static str, f64)>,
}

impl Laps {
    /// Records nothing.
    pub fn off() -> Laps {
        Laps::default()
    }

    /// Starts the clock now.
    pub fn on() -> Laps {
        Laps { last: Some(Instant::now()), parts: Vec::new() }
    }

    /// The time since the previous lap (or since `on`) goes to `part`.
    pub fn lap(&mut self, part: &'static str) {
        let Some(last) = self.last else { return };
        let now = Instant::now();
        let dt = (now - last).as_secs_f64();
        match self.parts.iter_mut().find(|(p, _)| *p == part) {
            Some((_, s)) => *s += dt,
            None => self.parts.push((part, dt)),
        }
        self.last = Some(now);
    }

    pub fn is_on(&self) -> bool {
        self.last.is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn laps_add_up_per_part_and_off_records_nothing() {
        let mut l = Laps::on();
        std::thread::sleep(std::time::Duration::from_millis(5));
        l.lap("a");
        l.lap("b");
        std::thread::sleep(std::time::Duration::from_millis(5));
        l.lap("a");
        assert_eq!(l.parts.iter().map(|p| p.0).collect::<Vec<_>>(), ["a", "b"]);
        assert!(l.parts[0].1 >= 0.009, "{:?}", l.parts);
        let mut off = Laps::off();
        off.lap("a");
        assert!(off.parts.is_empty() && !off.is_on());
    }
}
