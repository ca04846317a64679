//! DDPM (Ho et al. 2020) as ChainedDiffuser uses it (MODEL.md, "Local trajectory
//! diffuser"): the `scaled_linear` beta schedule for positions and `squaredcos_cap_v2`
//! for rotations (two schedules, one network), forward noising, and the ancestral sampler
//! of the paper's Eq. 5, x_{t-1} = lambda_t x0_hat + gamma_t x_t + sigma_t z, with the
//! coefficients of its Eqs. 9-11 (the Gaussian posterior q(x_{t-1} | x_t, x0)).

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// Which beta schedule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BetaSchedule {
    /// betas = linspace(sqrt(beta_start), sqrt(beta_end), K)^2 (beta 1e-4 .. 0.02).
    ScaledLinear,
    /// alpha_bar(t) = cos(((t / K) + 0.008) / 1.008 * pi / 2)^2, betas capped at 0.999.
    SquaredcosCapV2,
}

/// What the denoiser predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PredictionType {
    /// The noise epsilon that was added.
    Epsilon,
    /// The clean sample x0.
    Sample,
}

pub const BETA_START: f64 = 1e-4;
pub const BETA_END: f64 = 0.02;
const MAX_BETA: f64 = 0.999;

/// A discrete schedule of K steps; index t = 0 is the least noisy step.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseSchedule {
    pub betas: Vec<f64>,
    pub alphas: Vec<f64>,
    pub alpha_bars: Vec<f64>,
}

/// The coefficients of Eq. 5 at one step (Eqs. 9-11).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosteriorCoefficients {
    /// Weight of the predicted clean sample: sqrt(alpha_bar_{t-1}) beta_t / (1 - alpha_bar_t).
    pub lambda: f64,
    /// Weight of the current sample: sqrt(alpha_t) (1 - alpha_bar_{t-1}) / (1 - alpha_bar_t).
    pub gamma: f64,
    /// Standard deviation: sqrt((1 - alpha_bar_{t-1}) / (1 - alpha_bar_t) beta_t).
    pub sigma: f64,
}

impl NoiseSchedule {
    pub fn new(kind: BetaSchedule, steps: usize) -> NoiseSchedule {
        assert!(steps >= 2, "a schedule needs at least two steps");
        let betas: Vec<f64> = match kind {
            BetaSchedule::ScaledLinear => {
                let (a, b) = (BETA_START.sqrt(), BETA_END.sqrt());
                (0..steps).map(|i| (a + (b - a) * i as f64 / (steps - 1) as f64).powi(2)).collect()
            }
            BetaSchedule::SquaredcosCapV2 => {
                let f = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
                (0..steps)
                    .map(|i| {
                        let (t1, t2) = (i as f64 / steps as f64, (i + 1) as f64 / steps as f64);
                        (1.0 - f(t2) / f(t1)).min(MAX_BETA)
                    })
                    .collect()
            }
        };
        let alphas: Vec<f64> = betas.iter().map(|b| 1.0 - b).collect();
        let mut alpha_bars = Vec::with_capacity(steps);
        let mut acc = 1.0;
        for a in &alphas {
            acc *= a;
            alpha_bars.push(acc);
        }
        NoiseSchedule { betas, alphas, alpha_bars }
    }

    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    pub fn posterior(&self, t: usize) -> PosteriorCoefficients {
        let ab = self.alpha_bars[t];
        let ab_prev = if t > 0 { self.alpha_bars[t - 1] } else { 1.0 };
        let beta = self.betas[t];
        PosteriorCoefficients {
            lambda: ab_prev.sqrt() * beta / (1.0 - ab),
            gamma: self.alphas[t].sqrt() * (1.0 - ab_prev) / (1.0 - ab),
            sigma: ((1.0 - ab_prev) / (1.0 - ab) * beta).max(1e-20).sqrt(),
        }
    }
}

/// Two schedules applied to the channels of one sample: the first `split` channels
/// (positions) follow `position`, the rest (rotations) follow `rotation`.
#[derive(Debug, Clone)]
pub struct ChannelSchedules {
    pub position: NoiseSchedule,
    pub rotation: NoiseSchedule,
    pub split: i64,
}

impl ChannelSchedules {
    /// Per-channel tensor (..., C) of a per-step quantity, for steps t (B,) -> (B, 1, C).
    fn per_channel(&self, t: &[usize], channels: i64, f: impl Fn(&NoiseSchedule, usize) -> f64) -> Tensor {
        let mut v = Vec::with_capacity(t.len() * channels as usize);
        for &ti in t {
            for c in 0..channels {
                let s = if c < self.split { &self.position } else { &self.rotation };
                v.push(f(s, ti) as f32);
            }
        }
        Tensor::from_slice(&v).view([t.len() as i64, 1, channels])
    }

    /// Forward noising: x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) eps, x0 (B, S, C).
    pub fn add_noise(&self, x0: &Tensor, eps: &Tensor, t: &[usize]) -> Tensor {
        let c = x0.size()[2];
        let a = self.per_channel(t, c, |s, i| s.alpha_bars[i].sqrt()).to_device(x0.device());
        let b = self.per_channel(t, c, |s, i| (1.0 - s.alpha_bars[i]).sqrt()).to_device(x0.device());
        x0 * a + eps * b
    }

    /// The clean sample implied by a prediction at step t (same t for the whole batch).
    pub fn x0_from_prediction(&self, x_t: &Tensor, prediction: &Tensor, t: usize, kind: PredictionType) -> Tensor {
        match kind {
            PredictionType::Sample => prediction.shallow_clone(),
            PredictionType::Epsilon => {
                let b = x_t.size()[0] as usize;
                let c = x_t.size()[2];
                let ts = vec![t; b];
                let a = self.per_channel(&ts, c, |s, i| s.alpha_bars[i].sqrt()).to_device(x_t.device());
                let s1 = self.per_channel(&ts, c, |s, i| (1.0 - s.alpha_bars[i]).sqrt()).to_device(x_t.device());
                (x_t - prediction * s1) / a
            }
        }
    }

    /// One step of Eq. 5 from x_t to x_{t-1}; `noise` is z ~ N(0, I) (unused at t = 0).
    pub fn step(&self, x_t: &Tensor, x0_hat: &Tensor, t: usize, noise: &Tensor) -> Tensor {
        let b = x_t.size()[0] as usize;
        let c = x_t.size()[2];
        let ts = vec![t; b];
        let dev = x_t.device();
        let lambda = self.per_channel(&ts, c, |s, i| s.posterior(i).lambda).to_device(dev);
        let gamma = self.per_channel(&ts, c, |s, i| s.posterior(i).gamma).to_device(dev);
        let mean = x0_hat * lambda + x_t * gamma;
        if t == 0 {
            return mean;
        }
        let sigma = self.per_channel(&ts, c, |s, i| s.posterior(i).sigma).to_device(dev);
        mean + noise * sigma
    }

    /// One deterministic DDIM step (Song et al. 2021, Eq. 12 with sigma = 0) from x_t to
    /// x_s for s < t (`s` None: to the clean sample, which is x0_hat): the noise implied by
    /// x0_hat at t, eps = (x_t - sqrt(ab_t) x0_hat) / sqrt(1 - ab_t), then
    /// x_s = sqrt(ab_s) x0_hat + sqrt(1 - ab_s) eps. Per channel group, each with its own
    /// schedule.
    pub fn ddim_step(&self, x_t: &Tensor, x0_hat: &Tensor, t: usize, s: Option<usize>) -> Tensor {
        let Some(s) = s else { return x0_hat.shallow_clone() };
        let b = x_t.size()[0] as usize;
        let c = x_t.size()[2];
        let dev = x_t.device();
        let (ts, ss) = (vec![t; b], vec![s; b]);
        let a_t = self.per_channel(&ts, c, |q, i| q.alpha_bars[i].sqrt()).to_device(dev);
        let n_t = self.per_channel(&ts, c, |q, i| (1.0 - q.alpha_bars[i]).sqrt()).to_device(dev);
        let a_s = self.per_channel(&ss, c, |q, i| q.alpha_bars[i].sqrt()).to_device(dev);
        let n_s = self.per_channel(&ss, c, |q, i| (1.0 - q.alpha_bars[i]).sqrt()).to_device(dev);
        let eps = (x_t - x0_hat * a_t) / n_t;
        x0_hat * a_s + eps * n_s
    }
}

/// The `n` steps a few-step sampler visits out of `k`, from the noisiest down: evenly
/// spaced over 0..k, always including k - 1 and 0.
pub fn sampling_schedule(k: usize, n: usize) -> Vec<usize> {
    assert!(n >= 2 && n <= k, "sampling steps {n} must be in 2..={k}");
    let mut steps: Vec<usize> = (0..n).map(|i| ((i * (k - 1)) as f64 / (n - 1) as f64).round() as usize).collect();
    steps.dedup();
    steps.reverse();
    steps
}

/// Sinusoidal embedding (B,) -> (B, dim) of a step or index (the transformer's).
pub fn sinusoidal(values: &Tensor, dim: i64) -> Tensor {
    let half = dim / 2;
    let freq = (Tensor::arange(half, (Kind::Float, values.device())) * (-(10000f64.ln()) / (half - 1).max(1) as f64)).exp();
    let arg = values.to_kind(Kind::Float).unsqueeze(-1) * freq;
    Tensor::cat(&[arg.sin(), arg.cos()], -1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn alpha_bars_match_closed_forms() {
        let k = 100;
        let s = NoiseSchedule::new(BetaSchedule::ScaledLinear, k);
        assert!((s.betas[0] - 1e-4).abs() < 1e-15 && (s.betas[k - 1] - 0.02).abs() < 1e-15);
        // middle beta: ((sqrt(1e-4) + sqrt(0.02)) / 2)^2 at the midpoint of an odd grid
        let s101 = NoiseSchedule::new(BetaSchedule::ScaledLinear, 101);
        let mid = ((1e-4f64.sqrt() + 0.02f64.sqrt()) / 2.0).powi(2);
        assert!((s101.betas[50] - mid).abs() < 1e-15);
        let prod: f64 = s.betas.iter().map(|b| 1.0 - b).product();
        assert!((s.alpha_bars[k - 1] - prod).abs() < 1e-15);
        // the cosine schedule's alpha_bar is the closed form f(t) / f(0) until the cap bites
        let c = NoiseSchedule::new(BetaSchedule::SquaredcosCapV2, k);
        let f = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        for i in [0usize, 10, 50, 90, 98] {
            let want = f((i + 1) as f64 / k as f64) / f(0.0);
            assert!((c.alpha_bars[i] - want).abs() < 1e-12, "step {i}: {} vs {want}", c.alpha_bars[i]);
        }
        assert!(c.betas.iter().all(|&b| b <= 0.999) && (c.betas[k - 1] - 0.999).abs() < 1e-12);
    }

    #[test]
    fn posterior_coefficients_are_the_gaussian_posterior() {
        // q(x_{t-1} | x_t, x0) from Bayes: precision = 1/(1 - ab_prev) + alpha_t / beta_t,
        // mean = (sqrt(ab_prev) x0 / (1 - ab_prev) + sqrt(alpha_t) x_t / beta_t) / precision
        for kind in [BetaSchedule::ScaledLinear, BetaSchedule::SquaredcosCapV2] {
            let s = NoiseSchedule::new(kind, 100);
            for t in [1usize, 5, 40, 99] {
                let (ab_prev, a, b) = (s.alpha_bars[t - 1], s.alphas[t], s.betas[t]);
                let precision = 1.0 / (1.0 - ab_prev) + a / b;
                let p = s.posterior(t);
                assert!((p.lambda - ab_prev.sqrt() / (1.0 - ab_prev) / precision).abs() < 1e-9);
                assert!((p.gamma - a.sqrt() / b / precision).abs() < 1e-9);
                assert!((p.sigma.powi(2) - 1.0 / precision).abs() < 1e-9);
            }
            let p0 = s.posterior(0);
            assert!((p0.lambda - 1.0).abs() < 1e-12 && p0.gamma.abs() < 1e-12);
        }
    }

    /// The paper's two schedules at K = 100, one channel each (position, rotation).
    fn paper_schedules() -> ChannelSchedules {
        ChannelSchedules {
            position: NoiseSchedule::new(BetaSchedule::ScaledLinear, 100),
            rotation: NoiseSchedule::new(BetaSchedule::SquaredcosCapV2, 100),
            split: 1,
        }
    }

    /// The Gaussian target N(mu, sd^2) per channel of the sampler tests.
    const TARGET: ([f64; 2], [f64; 2]) = ([0.3, -0.5], [0.2, 0.1]);

    /// E[eps | x_t] for x0 ~ N(mu, sd^2): b (x_t - a mu) / (a^2 sd^2 + b^2), per channel:
    /// the exact noise predictor of the target.
    fn exact_eps(sched: &ChannelSchedules, x: &Tensor, t: usize) -> Tensor {
        let (mu, sd) = TARGET;
        let ab = [sched.position.alpha_bars[t], sched.rotation.alpha_bars[t]];
        let row = |f: &dyn Fn(usize) -> f64| Tensor::from_slice(&[0, 1].map(|c| f(c) as f32)).view([1, 1, 2]);
        let a = row(&|c| ab[c].sqrt());
        let b = row(&|c| (1.0 - ab[c]).sqrt());
        let var = row(&|c| ab[c] * sd[c] * sd[c] + 1.0 - ab[c]);
        &b * (x - &a * row(&|c| mu[c])) / var
    }

    /// With the exact noise predictor of a Gaussian target N(mu, s^2), the sampler's output
    /// has the mean and variance that the exact linear-Gaussian recursion of Eq. 5 gives,
    /// and these are close to the target's. Not equal: DDPM's posterior variance leaves out
    /// lambda_t^2 Var[x0 | x_t] (13% low in std for the cosine schedule at K = 100), and
    /// `scaled_linear` at K = 100 ends at alpha_bar = 0.48, so x_K ~ N(0, I) is not the true
    /// marginal (the mean comes out 4% short). Both are properties of the schedules the
    /// paper uses, which this test pins down.
    #[test]
    fn sampling_with_a_perfect_noise_predictor_reproduces_a_gaussian() {
        let sched = paper_schedules();
        let (mu, sd) = TARGET;
        let n = 4000i64;
        let mut rng = Rng::new(11, 0);
        let mut normal = |shape: [i64; 3]| {
            let v: Vec<f32> = (0..shape.iter().product::<i64>()).map(|_| rng.normal() as f32).collect();
            Tensor::from_slice(&v).view(shape)
        };
        let mut x = normal([n, 1, 2]);
        let (mut m_exact, mut v_exact) = ([0.0f64; 2], [1.0f64; 2]);
        for t in (0..100).rev() {
            let ab = [sched.position.alpha_bars[t], sched.rotation.alpha_bars[t]];
            let eps = exact_eps(&sched, &x, t);
            let x0 = sched.x0_from_prediction(&x, &eps, t, PredictionType::Epsilon);
            x = sched.step(&x, &x0, t, &normal([n, 1, 2]));
            // the same step in closed form: E[x0 | x_t] = mu + k (x_t - a mu)
            for c in 0..2 {
                let s = if c == 0 { &sched.position } else { &sched.rotation };
                let p = s.posterior(t);
                let (ac, bc) = (ab[c].sqrt(), (1.0 - ab[c]).sqrt());
                let k = ac * sd[c] * sd[c] / (ac * ac * sd[c] * sd[c] + bc * bc);
                m_exact[c] = p.lambda * (mu[c] + k * (m_exact[c] - ac * mu[c])) + p.gamma * m_exact[c];
                v_exact[c] = (p.lambda * k + p.gamma).powi(2) * v_exact[c] + if t > 0 { p.sigma * p.sigma } else { 0.0 };
            }
        }
        for c in 0..2 {
            let col = x.select(2, c as i64).flatten(0, -1);
            let m = col.mean(Kind::Double).double_value(&[]);
            let s = col.std(true).double_value(&[]);
            let se = v_exact[c].sqrt() / (n as f64).sqrt();
            assert!((m - m_exact[c]).abs() < 4.0 * se, "channel {c}: mean {m} vs exact {}", m_exact[c]);
            assert!((s / v_exact[c].sqrt() - 1.0).abs() < 0.05, "channel {c}: std {s} vs exact {}", v_exact[c].sqrt());
            assert!((m - mu[c]).abs() < 0.05 * mu[c].abs() + 4.0 * se, "channel {c}: mean {m} vs target {}", mu[c]);
            assert!((s / sd[c] - 1.0).abs() < 0.16, "channel {c}: std {s} vs target {}", sd[c]);
        }
    }

    #[test]
    fn sampling_schedule_spans_the_training_steps() {
        assert_eq!(sampling_schedule(100, 10), vec![99, 88, 77, 66, 55, 44, 33, 22, 11, 0]);
        assert_eq!(sampling_schedule(100, 100), (0..100).rev().collect::<Vec<_>>());
        assert_eq!(sampling_schedule(10, 2), vec![9, 0]);
        let s = sampling_schedule(100, 7);
        assert!(s.len() == 7 && s.windows(2).all(|w| w[0] > w[1]) && s[0] == 99 && s[6] == 0);
    }

    /// DDIM with the exact noise predictor of a Gaussian target N(mu, sd^2), started from the
    /// true marginal at the noisiest step: deterministic (the same start gives the same
    /// sample), the mean is mu at any number of steps (E[x0_hat] = mu at every step), and the
    /// spread is the one the exact linear recursion of its update gives. That spread is
    /// short of sd, the more so the fewer the steps (a first-order solver of the probability
    /// flow): at 10 steps 0.88 sd for `scaled_linear` and 0.61 sd for `squaredcos_cap_v2`,
    /// at 100 steps 0.99 and 0.93. Few-step samples lean towards the conditional mean.
    #[test]
    fn ddim_with_a_perfect_noise_predictor_keeps_the_targets_mean_in_few_steps() {
        let sched = paper_schedules();
        let (mu, sd) = TARGET;
        let n = 4000i64;
        let ab = |t: usize| [sched.position.alpha_bars[t], sched.rotation.alpha_bars[t]];
        let mut rng = Rng::new(12, 0);
        let z: Vec<f32> = (0..n * 2).map(|_| rng.normal() as f32).collect();
        let mut spread = Vec::new();
        for sampling_steps in [10usize, 100] {
            let steps = sampling_schedule(100, sampling_steps);
            let t0 = steps[0];
            let start: Vec<f32> = (0..(n * 2) as usize)
                .map(|i| {
                    let (c, a) = (i % 2, ab(t0)[i % 2]);
                    (a.sqrt() * mu[c] + (a * sd[c] * sd[c] + 1.0 - a).sqrt() * z[i] as f64) as f32
                })
                .collect();
            let run = || {
                let mut x = Tensor::from_slice(&start).view([n, 1, 2]);
                for (i, &t) in steps.iter().enumerate() {
                    let eps = exact_eps(&sched, &x, t);
                    let x0 = sched.x0_from_prediction(&x, &eps, t, PredictionType::Epsilon);
                    x = sched.ddim_step(&x, &x0, t, steps.get(i + 1).copied());
                }
                x
            };
            let (x, again) = (run(), run());
            assert_eq!(f64::try_from((&x - &again).abs().max()).unwrap(), 0.0, "DDIM draws no noise");
            // the exact recursion: x_s - a_s mu = c (x_t - a_t mu), c = (a_s a_t sd^2 + n_s n_t) / V_t; last step x0_hat
            let mut row = [0.0f64; 2];
            for c in 0..2 {
                let mut scale = 1.0f64;
                for (i, &t) in steps.iter().enumerate() {
                    let (a_t, n_t) = (ab(t)[c].sqrt(), (1.0 - ab(t)[c]).sqrt());
                    let v_t = a_t * a_t * sd[c] * sd[c] + n_t * n_t;
                    let (a_s, n_s) = match steps.get(i + 1) {
                        Some(&s) => (ab(s)[c].sqrt(), (1.0 - ab(s)[c]).sqrt()),
                        None => (1.0, 0.0),
                    };
                    scale *= (a_s * a_t * sd[c] * sd[c] + n_s * n_t) / v_t;
                }
                let want_sd = scale * (ab(t0)[c] * sd[c] * sd[c] + 1.0 - ab(t0)[c]).sqrt();
                let xc = x.select(2, c as i64);
                let (m, s) = (f64::try_from(xc.mean(Kind::Float)).unwrap(), f64::try_from(xc.std(true)).unwrap());
                assert!((m - mu[c]).abs() < 4.0 * s / (n as f64).sqrt() + 1e-4, "{sampling_steps} steps, channel {c}: mean {m} vs {}", mu[c]);
                assert!((s / want_sd - 1.0).abs() < 0.05, "{sampling_steps} steps, channel {c}: sd {s} vs the recursion's {want_sd}");
                row[c] = want_sd / sd[c];
            }
            spread.push(row);
        }
        let [few, all] = [spread[0], spread[1]];
        assert!((few[0] - 0.878).abs() < 0.01 && (few[1] - 0.612).abs() < 0.01, "10 steps: {few:?}");
        assert!(all[0] > 0.98 && all[1] > 0.92 && all[0] > few[0] && all[1] > few[1], "100 steps: {all:?}");
    }

    #[test]
    fn noising_and_recovering_x0_are_inverse() {
        let sched = ChannelSchedules {
            position: NoiseSchedule::new(BetaSchedule::ScaledLinear, 100),
            rotation: NoiseSchedule::new(BetaSchedule::SquaredcosCapV2, 100),
            split: 3,
        };
        let x0 = Tensor::rand([2, 5, 9], (Kind::Float, tch::Device::Cpu)) * 2.0 - 1.0;
        let eps = Tensor::randn([2, 5, 9], (Kind::Float, tch::Device::Cpu));
        for t in [0usize, 30, 99] {
            let xt = sched.add_noise(&x0, &eps, &[t, t]);
            let back = sched.x0_from_prediction(&xt, &eps, t, PredictionType::Epsilon);
            let err = (&back - &x0).abs().max().double_value(&[]);
            assert!(err < if t == 99 { 5e-2 } else { 1e-4 }, "t {t}: {err}");
        }
    }
}
