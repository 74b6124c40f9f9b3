//! Adam (candle's AdamW update without weight decay) fused in place over the parameters.

use candle_core::DType;

/// Adam as in A.1: candle's `AdamW` update without weight decay (default betas 0.9 / 0.999,
/// eps 1e-8), fused into one pass per parameter.
///
/// candle's `AdamW::step` runs ~12 tensor ops per parameter, each allocating and streaming the
/// whole tensor (4M parameters: ~200 MB of memory traffic per step, the optimizer was a quarter
/// of the step). This applies the same f32 operations in the same order to each element in
/// place (so results are bit-identical to candle's; a test checks it), reading the parameter,
/// gradient and moments once.
pub(crate) struct Adam {
    vars: Vec<(candle_core::Var, AdamMoments)>,
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step_t: i32,
}

struct AdamMoments {
    m: std::sync::Mutex<Vec<f32>>,
    v: std::sync::Mutex<Vec<f32>>,
}

/// One fused update with the step's constants.
struct AdamUpdate<'a> {
    mom: &'a AdamMoments,
    c: crate::ignet::ops::AdamConsts,
}

impl candle_core::InplaceOp2 for AdamUpdate<'_> {
    fn name(&self) -> &'static str {
        "ignet-adam"
    }

    fn cpu_fwd(
        &self,
        s1: &mut candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> candle_core::Result<()> {
        use candle_core::CpuStorage as S;
        let (S::F32(theta), S::F32(g)) = (s1, s2) else { candle_core::bail!("ignet-adam: f32 parameters only") };
        let (Some((t0, t1)), Some((g0, g1))) = (l1.contiguous_offsets(), l2.contiguous_offsets()) else {
            candle_core::bail!("ignet-adam: contiguous parameter and gradient expected")
        };
        let (theta, g) = (&mut theta[t0..t1], &g[g0..g1]);
        let mut m = self.mom.m.lock().expect("adam moments");
        let mut v = self.mom.v.lock().expect("adam moments");
        if theta.len() != g.len() || m.len() != g.len() {
            candle_core::bail!("ignet-adam: {} parameters, {} gradients, {} moments", theta.len(), g.len(), m.len());
        }
        crate::ignet::ops::adam_update(theta, g, &mut m, &mut v, self.c);
        Ok(())
    }
}

impl Adam {
    pub(crate) fn new(vars: Vec<candle_core::Var>, lr: f64) -> candle_core::Result<Self> {
        let d = candle_nn::ParamsAdamW::default();
        let vars = vars
            .into_iter()
            .filter(|v| v.dtype() == DType::F32)
            .map(|v| {
                let n = v.elem_count();
                (v, AdamMoments { m: std::sync::Mutex::new(vec![0.0; n]), v: std::sync::Mutex::new(vec![0.0; n]) })
            })
            .collect();
        Ok(Self { vars, lr, beta1: d.beta1, beta2: d.beta2, eps: d.eps, step_t: 0 })
    }

    /// (lr, beta1, beta2, eps).
    pub(crate) fn hyper(&self) -> (f64, f64, f64, f64) {
        (self.lr, self.beta1, self.beta2, self.eps)
    }

    /// The optimizer's state for a resumable run: the step count and each parameter's
    /// moments (m, v), keyed by the parameter's tensor id.
    pub(crate) fn state(&self) -> (i32, Vec<(candle_core::TensorId, Vec<f32>, Vec<f32>)>) {
        let moments = self
            .vars
            .iter()
            .map(|(var, mom)| (var.as_tensor().id(), mom.m.lock().expect("moments").clone(), mom.v.lock().expect("moments").clone()))
            .collect();
        (self.step_t, moments)
    }

    /// Restore what [`Adam::state`] returned (for the same parameters, by tensor id).
    pub(crate) fn restore(&mut self, step_t: i32, mut moment: impl FnMut(candle_core::TensorId) -> Option<(Vec<f32>, Vec<f32>)>) -> Result<(), String> {
        for (var, mom) in &self.vars {
            let (m, v) = moment(var.as_tensor().id()).ok_or("a parameter has no saved moments")?;
            if m.len() != var.elem_count() || v.len() != var.elem_count() {
                return Err(format!("saved moments of {} values for a parameter of {}", m.len(), var.elem_count()));
            }
            *mom.m.lock().expect("moments") = m;
            *mom.v.lock().expect("moments") = v;
        }
        self.step_t = step_t;
        Ok(())
    }

    pub(crate) fn step(&mut self, grads: &candle_core::backprop::GradStore) -> candle_core::Result<()> {
        self.step_t += 1;
        let c = crate::ignet::ops::AdamConsts::at_step(self.lr, self.beta1, self.beta2, self.eps, self.step_t);
        for (var, mom) in &self.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                let g = g.contiguous()?;
                let op = AdamUpdate { mom, c };
                var.as_tensor().inplace_op2(&g, &op)?;
            }
        }
        Ok(())
    }
}
