//! The per-sample kernel: one fixed-size chunk of rows, deterministic signals plus the
//! chunk's white-noise streams.

use super::geometry::mat_vec;
use super::jitter::TableJitter;
use super::noise::{normal, purpose, stream};
use super::scale_model::ScaleModel;
use super::table_errors::{EncoderError, NodeState, TableErrors};
use super::trajectory::{Profile, RippleModel};

/// Resolved per-run constants for the sample kernel (SI / pulse units).
pub(super) struct Ctx {
    pub(super) dt: f64,
    pub(super) inner: Profile,
    pub(super) outer: Profile,
    pub(super) ripple: RippleModel,
    /// Inner-axis angle jitter (real motion), if on.
    pub(super) jitter: Option<TableJitter>,
    pub(super) w_enu: [f64; 3],
    pub(super) g: f64,
    /// `diag(1/S) C_b^a K M`: body angle (rad) -> pulses.
    pub(super) gyro_map: [[f64; 3]; 3],
    /// Constant rates in pulses/s: `diag(1/S) (C_b^a eps + b)`.
    pub(super) const_rate: [f64; 3],
    pub(super) trend: Option<([f64; 3], [f64; 3])>,
    pub(super) thermal_tau: f64,
    pub(super) run_s: f64,
    /// `(k, A cos(phase) / S, A sin(phase) / S)` per gyro, pulses/s.
    pub(super) harmonics: Vec<(usize, [f64; 3], [f64; 3])>,
    pub(super) hkmax: usize,
    pub(super) arw_std: [f64; 3],
    /// Slow rate noise (bias instability + rate random walk) per gyro, pulses/s, on the grid
    /// of every `SLOW_STEP`-th sample instant.
    pub(super) slow: [Vec<f64>; 3],
    /// `C_b^a` with the IMU's mounting tilt and the accelerometers' scale factors and
    /// misalignments: body specific force -> a-frame accelerometers.
    pub(super) acc_map: [[f64; 3]; 3],
    /// Turntable imperfections and the lever arm (`None`: the ideal table's fast path).
    pub(super) table_errors: Option<TableErrors>,
    /// Scale factor versus rate (`None`: constant scale factors).
    pub(super) scale: Option<ScaleModel>,
    /// Encoder errors of the inner and the outer axis (`None`: exact encoders).
    pub(super) encoder_error: Option<[EncoderError; 2]>,
    pub(super) acc: Option<AccCtx>,
    pub(super) delay: f64,
    pub(super) enc_res: f64,
    pub(super) enc_noise: f64,
    pub(super) temp: (f64, f64),
    pub(super) seed: u64,
}

pub(super) struct AccCtx {
    pub(super) vrw_std: f64,
    pub(super) bias: [f64; 3],
}

/// Output slices of one chunk.
pub(super) struct ChunkOut<'a> {
    pub(super) index: usize,
    pub(super) start: usize,
    pub(super) gyro: [&'a mut [i64]; 3],
    pub(super) acc: Option<[&'a mut [f64]; 3]>,
    pub(super) inner: &'a mut [f64],
    pub(super) outer: &'a mut [f64],
    pub(super) temp: &'a mut [f64],
}

/// 3-point Gauss-Legendre node offsets from the interval midpoint, in units of dt.
const RAD_TO_DEG: f64 = 180.0 / std::f64::consts::PI;
const GL_H: f64 = 0.387_298_334_620_741_7; // sqrt(3/5) / 2
const GL_W: [f64; 3] = [5.0 / 18.0, 8.0 / 18.0, 5.0 / 18.0];
/// Rows between exact `sin_cos` re-anchorings of the angle recurrences.
const ANCHOR: u64 = 32;
/// Slow-noise grid step in samples (0.1 s at 200 Hz). `CHUNK` is a multiple of it.
pub(crate) const SLOW_STEP: usize = 20;

/// `floor` without a libm call or int conversion (baseline x86-64 has no SSE4.1 `roundsd`):
/// adding and removing 1.5 * 2^52 rounds to the nearest integer for |x| < 2^51.
#[inline]
pub(crate) fn fast_floor(x: f64) -> f64 {
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    if x.abs() < 2.0e15 {
        let r = (x + MAGIC) - MAGIC;
        if r > x { r - 1.0 } else { r }
    } else {
        x.floor()
    }
}

/// Wraps to `[0, 360)` and rounds to the encoder grid (`inv_res = 1 / resolution`, 0 = none).
fn wrap_deg(x: f64, res: f64, inv_res: f64) -> f64 {
    const INV_360: f64 = 1.0 / 360.0;
    let mut w = x - 360.0 * fast_floor(x * INV_360);
    if res > 0.0 {
        w = fast_floor(w * inv_res + 0.5) * res;
    }
    if w >= 360.0 {
        w -= 360.0;
    }
    if w < 0.0 { w + 360.0 } else { w }
}

const S1: f64 = -1.0 / 6.0;
const S2: f64 = 1.0 / 120.0;
const S3: f64 = -1.0 / 5040.0;
const S4: f64 = 1.0 / 362_880.0;
const S5: f64 = -1.0 / 39_916_800.0;
const C1: f64 = -0.5;
const C2: f64 = 1.0 / 24.0;
const C3: f64 = -1.0 / 720.0;
const C4: f64 = 1.0 / 40320.0;
const C5: f64 = -1.0 / 3_628_800.0;

/// `(sin d, cos d)`: Taylor series for |d| < 0.1 (truncation < 1e-20), `sin_cos` otherwise.
#[inline]
fn small_sin_cos(d: f64) -> (f64, f64) {
    let a = d.abs();
    if a < 1e-3 {
        // Truncation below 1e-17 relative.
        let d2 = d * d;
        (d * (1.0 + d2 * (S1 + d2 * S2)), 1.0 + d2 * (C1 + d2 * C2))
    } else if a < 0.1 {
        let d2 = d * d;
        let s = d * (1.0 + d2 * (S1 + d2 * (S2 + d2 * (S3 + d2 * (S4 + d2 * S5)))));
        let c = 1.0 + d2 * (C1 + d2 * (C2 + d2 * (C3 + d2 * (C4 + d2 * C5))));
        (s, c)
    } else {
        d.sin_cos()
    }
}

/// `sin(x) / x`.
#[inline]
fn sinc(x: f64) -> f64 {
    if x.abs() < 0.1 {
        let x2 = x * x;
        1.0 + x2 * (S1 + x2 * (S2 + x2 * (S3 + x2 * (S4 + x2 * S5))))
    } else {
        x.sin() / x
    }
}

#[inline]
fn cmul(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    // (cos, sin) pairs: e^{i(x + y)}.
    (a.0 * b.0 - a.1 * b.1, a.1 * b.0 + a.0 * b.1)
}

/// Offsets (in samples, from the interval midpoint) at which an axis is evaluated: the two
/// outer Gauss-Legendre nodes, the interval start and the interval end.
const OFF_GL_LO: usize = 0;
const OFF_GL_HI: usize = 1;
const OFF_START: usize = 2;
const OFF_END: usize = 3;
/// Slot for the encoder instant `t_end - delay`.
const OFF_ENC: usize = 4;

/// Angle, rate and `(cos, sin)` of an axis at the midpoint of each sample interval, advanced
/// row by row by exact local increments and re-anchored with `sin_cos` every `ANCHOR` rows and
/// at every piece change, plus `(cos, sin)` of the offsets from the midpoint to fixed instants
/// (cached for constant-rate pieces).
struct AxisTrig {
    piece: usize,
    next_anchor: u64,
    prev_row: u64,
    th: f64,
    w: f64,
    cs: (f64, f64),
    offs: [f64; 5],
    off_d: [f64; 5],
    off_cs: [(f64, f64); 5],
    step_cs: (f64, f64),
    cache_piece: usize,
}

impl AxisTrig {
    fn new(enc_offset: f64) -> Self {
        Self {
            piece: 0,
            next_anchor: 0,
            prev_row: u64::MAX,
            th: 0.0,
            w: 0.0,
            cs: (1.0, 0.0),
            offs: [-GL_H, GL_H, -0.5, 0.5, enc_offset],
            off_d: [0.0; 5],
            off_cs: [(1.0, 0.0); 5],
            step_cs: (1.0, 0.0),
            cache_piece: usize::MAX,
        }
    }

    #[inline]
    fn advance(&mut self, prof: &Profile, row: u64, dt: f64) {
        let pi = prof.piece_for_row(row, self.piece);
        let p = &prof.pieces[pi];
        let u = (row - p.k0) as f64 * dt + 0.5 * dt;
        let (th, w) = prof.eval_local(pi, u);
        if pi != self.cache_piece || p.a != 0.0 {
            for k in 0..5 {
                let h = self.offs[k] * dt;
                // theta(u + h) - theta(u), no cancellation.
                self.off_d[k] = h * (w + 0.5 * p.a * h);
                let (s, c) = small_sin_cos(self.off_d[k]);
                self.off_cs[k] = (c, s);
            }
            // theta(u) - theta(u - dt).
            let (s, c) = small_sin_cos(dt * (p.w0 + p.a * (u - 0.5 * dt)));
            self.step_cs = (c, s);
            self.cache_piece = pi;
        }
        if pi != self.piece || row >= self.next_anchor || row != self.prev_row.wrapping_add(1) {
            let (s, c) = th.sin_cos();
            self.cs = (c, s);
            self.next_anchor = row + ANCHOR;
        } else {
            self.cs = cmul(self.cs, self.step_cs);
        }
        self.piece = pi;
        self.prev_row = row;
        self.th = th;
        self.w = w;
    }

    /// `(cos, sin)` at offset slot `k`.
    #[inline]
    fn cs_at(&self, k: usize) -> (f64, f64) {
        cmul(self.cs, self.off_cs[k])
    }

    /// Rate at offset slot `k`.
    #[inline]
    fn rate_at(&self, prof: &Profile, k: usize, dt: f64) -> f64 {
        self.w + prof.pieces[self.piece].a * self.offs[k] * dt
    }
}

impl Ctx {
    /// Fills one chunk of rows.
    pub(super) fn fill(&self, out: ChunkOut<'_>) {
        let ChunkOut {
            index,
            start,
            gyro: [g0, g1, g2],
            mut acc,
            inner,
            outer,
            temp,
        } = out;
        let n = inner.len();
        let dt = self.dt;
        let mut rng_g = stream(self.seed, purpose::GYRO_WHITE, index as u64);
        let mut rng_a = stream(self.seed, purpose::ACC_WHITE, index as u64);
        let mut rng_e = stream(self.seed, purpose::ENCODER, index as u64);
        // The encoder instant t_end - delay lies in the row's interval when 0 <= delay <= dt.
        let enc_fast = (0.0..=dt).contains(&self.delay);
        let enc_off = if enc_fast { 0.5 - self.delay / dt } else { 0.0 };
        let mut ti = AxisTrig::new(enc_off);
        let mut to = AxisTrig::new(enc_off);
        let (sb_static, cb_static) = self.outer.pieces[0].th0.sin_cos();
        let inv_res = if self.enc_res > 0.0 {
            1.0 / self.enc_res
        } else {
            0.0
        };
        let inv_run = 1.0 / self.run_s;
        let inv_dt = 1.0 / dt;
        let inv_step = 1.0 / SLOW_STEP as f64;
        let outer_static_deg = {
            let be = self.outer.pieces[0].th0;
            let be = self
                .encoder_error
                .as_ref()
                .map_or(be, |[_, e]| be + e.at(be));
            wrap_deg(be * RAD_TO_DEG, self.enc_res, inv_res)
        };
        let mut pows: Vec<(f64, f64)> = vec![(1.0, 0.0); self.hkmax + 1];
        let mut sincs: Vec<f64> = vec![1.0; self.harmonics.len()];
        let mut sinc_rate = 0.0;
        // exp(-t / tau) at the row end, advanced by a constant factor, re-anchored per ANCHOR rows.
        let step = (-dt / self.thermal_tau).exp();
        let half_back = (0.5 * dt / self.thermal_tau).exp();
        let mut e_end = 1.0;
        let ripple_on = !self.ripple.is_empty();
        let jitter = self.jitter.as_ref();
        // The inner angle departs from its nominal profile by the ripple and the jitter.
        let moved = ripple_on || jitter.is_some();
        // Ripple plus jitter angle at the start of the current row.
        let mut rip0 = 0.0;
        let mut run_hint = 0;
        for j in 0..n {
            let row = (start + j) as u64;
            let t0 = row as f64 * dt;
            let t1 = t0 + dt;
            ti.advance(&self.inner, row, dt);
            if !self.outer.is_static {
                to.advance(&self.outer, row, dt);
            }
            // Rate ripple and jitter: theta = theta_nom + delta(theta_nom) + j(t). Their
            // increment over the row is exactly delta(t1) - delta(t0) + j[row + 1] - j[row];
            // inside the row both are interpolated linearly (the jitter is linear there by
            // construction; the ripple only rotates the Earth-rate and harmonic arguments by
            // ~1e-5 rad).
            let (rip1, rip_rate) = if moved {
                if j == 0 {
                    if ripple_on {
                        let cs = ti.cs_at(OFF_START);
                        rip0 = self.ripple.eval_cs(cs.0, cs.1, 0.0).0;
                    }
                    if let Some(jt) = jitter {
                        rip0 += jt.at_row(row);
                    }
                }
                let mut r1 = 0.0;
                if ripple_on {
                    let cs = ti.cs_at(OFF_END);
                    r1 = self.ripple.eval_cs(cs.0, cs.1, 0.0).0;
                }
                if let Some(jt) = jitter {
                    r1 += jt.at_row(row + 1);
                }
                (r1, (r1 - rip0) * inv_dt)
            } else {
                (0.0, 0.0)
            };
            let mut wb = [0.0; 3];
            let mut fb = [0.0; 3];
            let mut mid_cs = (1.0, 0.0);
            for (slot, w) in [Some(OFF_GL_LO), None, Some(OFF_GL_HI)]
                .into_iter()
                .zip(GL_W)
            {
                let (mut cs, wn, x) = match slot {
                    Some(k) => (ti.cs_at(k), ti.rate_at(&self.inner, k, dt), ti.offs[k]),
                    None => (ti.cs, ti.w, 0.0),
                };
                if moved {
                    let d = rip0 + (x + 0.5) * (rip1 - rip0);
                    let (sd, cd) = small_sin_cos(d);
                    cs = cmul(cs, (cd, sd));
                }
                if slot.is_none() {
                    mid_cs = cs;
                }
                let (c, s) = cs;
                let (sb, cb, bed) = if self.outer.is_static {
                    (sb_static, cb_static, 0.0)
                } else {
                    let (cb, sb) = match slot {
                        Some(k) => to.cs_at(k),
                        None => to.cs,
                    };
                    let bed = match slot {
                        Some(k) => to.rate_at(&self.outer, k, dt),
                        None => to.w,
                    };
                    (sb, cb, bed)
                };
                if let Some(te) = &self.table_errors {
                    let node = NodeState {
                        c,
                        s,
                        theta: ti.th + x * dt * ti.w,
                        w_in: wn,
                        a_in: self.inner.pieces[ti.piece].a,
                        cb,
                        sb,
                        w_out: bed,
                        a_out: if self.outer.is_static {
                            0.0
                        } else {
                            self.outer.pieces[to.piece].a
                        },
                    };
                    let (wn_b, fn_b) = te.node(&node, self.w_enu, self.g);
                    for k in 0..3 {
                        wb[k] += w * wn_b[k];
                        fb[k] += w * fn_b[k];
                    }
                    continue;
                }
                let vx = self.w_enu[0];
                let vy = cb * self.w_enu[1] + sb * self.w_enu[2];
                let vz = -sb * self.w_enu[1] + cb * self.w_enu[2];
                wb[0] += w * (bed * c + c * vx + s * vy);
                wb[1] += w * (-bed * s - s * vx + c * vy);
                wb[2] += w * (wn + vz);
                fb[0] += w * (s * sb);
                fb[1] += w * (c * sb);
                fb[2] += w * cb;
            }
            wb[2] += rip_rate;
            // Periodic errors: integral over the sample of A sin(k theta + phi) with theta linear
            // about the midpoint = sin(k theta_mid + phi) sinc(k theta_dot dt / 2).
            let mut per = [0.0; 3];
            if !self.harmonics.is_empty() {
                // e^{ik theta} = e^{i(k/2) theta} e^{i(k - k/2) theta}: short dependency chains.
                pows[1] = mid_cs;
                for k in 2..pows.len() {
                    pows[k] = cmul(pows[k / 2], pows[k - k / 2]);
                }
                // The sinc factors use the nominal rate (the ripple changes them by ~1e-9
                // relative) and are cached while that rate is constant.
                if ti.w != sinc_rate {
                    sinc_rate = ti.w;
                    let half = 0.5 * sinc_rate * dt;
                    for (f, (k, _, _)) in sincs.iter_mut().zip(&self.harmonics) {
                        *f = sinc(*k as f64 * half);
                    }
                }
                for ((k, ac, asn), f) in self.harmonics.iter().zip(&sincs) {
                    let (ck, sk) = pows[*k];
                    for i in 0..3 {
                        per[i] += f * (ac[i] * sk + asn[i] * ck);
                    }
                }
            }
            if (j as u64).is_multiple_of(ANCHOR) {
                e_end = (-t1 / self.thermal_tau).exp();
            } else {
                e_end *= step;
            }
            let mut rate = self.const_rate;
            if let Some((amp, slope)) = &self.trend {
                let tm = t0 + 0.5 * dt;
                let rise = 1.0 - e_end * half_back;
                for i in 0..3 {
                    rate[i] += amp[i] * rise + slope[i] * (tm * inv_run);
                }
            }
            // Slow noise: linear between grid nodes, so the sample mean is the value at the
            // interval midpoint.
            let m = row as usize / SLOW_STEP;
            let frac = ((row as usize % SLOW_STEP) as f64 + 0.5) * inv_step;
            let mut inc = mat_vec(&self.gyro_map, wb);
            if let Some(sm) = &self.scale {
                let offsets = sm.offsets(row, &mut run_hint);
                sm.apply(&mut inc, t0 + 0.5 * dt, offsets);
            }
            for (i, g) in [&mut *g0, &mut *g1, &mut *g2].into_iter().enumerate() {
                let sl = &self.slow[i];
                let slow = if sl.is_empty() {
                    0.0
                } else {
                    sl[m] + frac * (sl[m + 1] - sl[m])
                };
                let mut v = (inc[i] + rate[i] + per[i] + slow) * dt;
                if self.arw_std[i] > 0.0 {
                    v += self.arw_std[i] * normal(&mut rng_g);
                }
                g[j] = v.to_bits() as i64;
            }
            if let (Some(a), Some(actx)) = (acc.as_mut(), self.acc.as_ref()) {
                let fa = mat_vec(&self.acc_map, fb);
                // The fast path's force is in units of g; the general one is in m/s^2.
                let force_scale = if self.table_errors.is_some() {
                    1.0
                } else {
                    self.g
                };
                for i in 0..3 {
                    let mut v = (fa[i] * force_scale + actx.bias[i]) * dt;
                    if actx.vrw_std > 0.0 {
                        v += actx.vrw_std * normal(&mut rng_a);
                    }
                    a[i][j] = v;
                }
            }
            // Turntable record at t1 - delay.
            let mut th_in = if enc_fast {
                let th = ti.th + ti.off_d[OFF_ENC];
                if ripple_on {
                    let cs = ti.cs_at(OFF_ENC);
                    th + self.ripple.eval_cs(cs.0, cs.1, 0.0).0
                } else {
                    th
                }
            } else {
                let te = t1 - self.delay;
                let (thn, wn) = self.inner.eval(te, ti.piece);
                thn + self.ripple.eval(thn, wn).0
            };
            if let Some(jt) = jitter {
                th_in += jt.at_position((row + 1) as f64 - self.delay * inv_dt);
            }
            if let Some([e_in, _]) = &self.encoder_error {
                th_in += e_in.at(th_in);
            }
            let mut ang_in = th_in * RAD_TO_DEG;
            if self.enc_noise > 0.0 {
                ang_in += self.enc_noise * normal(&mut rng_e);
            }
            inner[j] = wrap_deg(ang_in, self.enc_res, inv_res);
            outer[j] = if self.outer.is_static && self.enc_noise == 0.0 {
                outer_static_deg
            } else {
                let mut be = if enc_fast && !self.outer.is_static {
                    to.th + to.off_d[OFF_ENC]
                } else {
                    self.outer.eval(t1 - self.delay, to.piece).0
                };
                if let Some([_, e_out]) = &self.encoder_error {
                    be += e_out.at(be);
                }
                let mut ang_out = be * RAD_TO_DEG;
                if self.enc_noise > 0.0 {
                    ang_out += self.enc_noise * normal(&mut rng_e);
                }
                wrap_deg(ang_out, self.enc_res, inv_res)
            };
            temp[j] = self.temp.0 + self.temp.1 * (1.0 - e_end);
            rip0 = rip1;
        }
    }
}
