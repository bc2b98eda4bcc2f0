//! The direct path fed one frame at a time, as the camera delivers them (issue 13 §2): each
//! frame is registered to its neighbour toward the reference and folded into the focus measure
//! while the lens moves on; [`DirectStream::finish`] runs only what needs every frame (peak,
//! regularisation, all-in-focus).
//!
//! Frames fold far to near, the reference (the farthest-focused frame) first, so each frame's
//! parent in the registration chain is already in when it arrives. A frame that arrives before
//! its turn waits in memory until the frames before it are in; [`DirectStream::finish`] folds
//! whatever still waits. The result equals [`super::reconstruct`] on the same frames (the
//! batch path folds in the same order).

use std::time::Instant;

use super::{
    check_frame, checked_window, direct, finish_direct, register, Folded, Method, Output, Params,
    Progress, ReconstructError, StackGeometry, Timer,
};
use crate::imageio::Image;
use register::{Chain, Pyramid, Warp};

/// Registration and focus measure folded so far.
pub struct DirectStream {
    geometry: StackGeometry,
    params: Params,
    win: direct::Window,
    frames: Vec<Option<Image>>,
    /// Each folded frame's warp to the reference (the optics' until it is folded).
    warps: Vec<Warp>,
    /// Registration by image (None in `Optics` mode).
    chain: Option<Chain>,
    /// The last folded frame's pyramid: the parent of the next one.
    parent: Option<Pyramid>,
    state: direct::FocusState,
    coarse: Option<(direct::FocusMeasure, direct::FocusState)>,
    grads: Vec<f64>,
    /// Frames folded: the next to fold is `n − 1 − folded`.
    folded: usize,
    /// Seconds spent folding (while acquiring).
    fold_s: f64,
}

impl DirectStream {
    /// A stream for a stack of this geometry (the optics' warps: the manifest's `scale`, else
    /// the thin lens), checked as [`super::reconstruct`] checks it.
    pub fn new(geometry: StackGeometry, params: &Params) -> Result<Self, ReconstructError> {
        if params.method != Method::Direct {
            return Err(ReconstructError::Param(
                "only the direct method reconstructs frame by frame".into(),
            ));
        }
        let win = checked_window(&geometry, params)?;
        let n = geometry.frames.len();
        let warps = geometry.warps();
        let reg = &params.registration;
        let chain = (reg.mode != register::Registration::Optics).then(|| {
            Chain::new(
                geometry.width,
                geometry.height,
                &warps,
                geometry.reference,
                reg,
            )
        });
        let p = &params.direct;
        let coarse = p.coarse_measure.filter(|&m| m != p.measure).and_then(|m2| {
            let (hw, hh) = direct::half_size(geometry.width, geometry.height);
            let hwin = direct::half_window(win, hw, hh)?;
            Some((m2, direct::FocusState::new(hwin)))
        });
        Ok(DirectStream {
            win,
            frames: (0..n).map(|_| None).collect(),
            warps,
            chain,
            parent: None,
            state: direct::FocusState::new(win),
            coarse,
            grads: vec![0.0; n],
            folded: 0,
            fold_s: 0.0,
            params: params.clone(),
            geometry,
        })
    }

    /// Take frame `k` (near → far order) and fold every frame whose turn has come.
    pub fn push(&mut self, k: usize, img: Image) -> Result<(), ReconstructError> {
        check_frame(&self.geometry, k, &img)?;
        let slot = self
            .frames
            .get_mut(k)
            .ok_or_else(|| ReconstructError::Frame {
                index: k,
                what: "no such frame in the stack".into(),
            })?;
        if slot.is_some() {
            return Err(ReconstructError::Frame {
                index: k,
                what: "given twice".into(),
            });
        }
        *slot = Some(img);
        // Far to near needs the reference last in the stack (as `Stack` sorts it); otherwise
        // every frame waits for `finish`.
        if self.geometry.reference + 1 == self.frames.len() {
            self.fold_ready();
        }
        Ok(())
    }

    /// Every frame is in.
    pub fn complete(&self) -> bool {
        self.frames.iter().all(Option::is_some)
    }

    /// Frames folded so far.
    pub fn folded(&self) -> usize {
        self.folded
    }

    fn fold_ready(&mut self) {
        let n = self.frames.len();
        while self.folded < n {
            let k = n - 1 - self.folded;
            let Some(img) = self.frames[k].as_ref() else {
                return;
            };
            let t = Instant::now();
            if let Some(chain) = &mut self.chain {
                let pyramid = chain.pyramid_of(img);
                self.warps[k] = chain.add(k, self.parent.as_ref(), &pyramid);
                if let Some(old) = self.parent.replace(pyramid) {
                    chain.recycle(old);
                }
            }
            let p = &self.params.direct;
            let warp = self.warps[k];
            let g = self
                .state
                .update(&[(k, img, &warp)], p.measure, p.window_radius);
            self.grads[k] = g.first().copied().unwrap_or(0.0);
            if let Some((m2, coarse)) = &mut self.coarse {
                if let Some(half) = direct::half_frame(img) {
                    let hw = direct::half_warp(&warp);
                    coarse.update(&[(k, &half, &hw)], *m2, p.window_radius.div_ceil(2));
                }
            }
            self.folded += 1;
            self.fold_s += t.elapsed().as_secs_f64();
        }
    }

    /// Every frame in: finish the reconstruction. A frame never given is an error.
    pub fn finish(mut self, progress: Progress) -> Result<Output, ReconstructError> {
        if let Some(k) = self.frames.iter().position(Option::is_none) {
            return Err(ReconstructError::Frame {
                index: k,
                what: "never arrived".into(),
            });
        }
        let mut timer = Timer::new();
        let (n, streamed) = (self.frames.len(), self.folded);
        if self.geometry.reference + 1 != n {
            // Frames could not fold as they came: fold them all now, as the batch path does.
            return super::reconstruct(
                &super::MemorySource {
                    geometry: self.geometry,
                    frames: self.frames.into_iter().flatten().collect(),
                },
                &self.params,
                progress,
            );
        }
        self.fold_ready();
        timer.lap("focus_measure (frames that waited)");
        let frames: Vec<Image> = self.frames.into_iter().flatten().collect();
        let (geometry, registration) = match self.chain {
            Some(chain) if n >= 2 => {
                let reg = chain.finish();
                let mut g = self.geometry;
                for (f, r) in g.frames.iter_mut().zip(&reg.frames) {
                    f.scale = r.scale;
                    f.shift_px = r.shift_px;
                }
                (g, Some(reg))
            }
            _ => (self.geometry, None),
        };
        self.state.set_guide(&frames, &self.warps);
        // The batch path sets the guide inside its focus measure; here it is a step of its own
        // (it was counted in the peak's time).
        timer.lap("guide (each pixel's sharpest frame, registered)");
        // The coarse measure's guide is never read.
        let coarse = self.coarse.map(|(_, c)| c);
        timer.out.insert(
            0,
            super::StageTime {
                stage: format!("register + focus_measure ({streamed} of {n} frames as they came)"),
                wall_s: self.fold_s,
            },
        );
        let folded = Folded {
            geometry,
            frames,
            state: self.state,
            coarse,
            grads: self.grads,
            registration,
        };
        finish_direct(folded, &self.params, self.win, timer, 0.0, progress)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reconstruct::{synth, FrameSource};

    fn render(n: usize, jitter: bool) -> synth::Synth {
        let (w, h) = (96, 72);
        let spec = synth::SynthSpec {
            width: w,
            height: h,
            channels: 3,
            focal_length_mm: 25.0,
            f_number: 2.0,
            pixel_pitch_um: 10.0,
            focus_distances_m: synth::focus_sweep(0.7, 1.8, n),
            seed: 3,
            uniform_blur: false,
            noise: if jitter { 0.01 } else { 0.0 },
        };
        synth::render(&spec, synth::slanted_plane(w, h, 0.8, 1.6))
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Frames in any order give what the batch path gives, bit for bit.
    #[test]
    fn streaming_equals_the_batch_path_in_any_arrival_order() {
        let s = render(7, true);
        let params = Params::default();
        let batch = super::super::reconstruct(&s.source, &params, &mut |_, _, _| {}).unwrap();
        let n = s.source.frames.len();
        let orders: [Vec<usize>; 3] = [
            (0..n).rev().collect(),
            (0..n).collect(),
            vec![3, 6, 5, 0, 4, 1, 2],
        ];
        for order in orders {
            let mut st = DirectStream::new(s.source.geometry().clone(), &params).unwrap();
            for &k in &order {
                st.push(k, s.source.load(k).unwrap()).unwrap();
            }
            if order[0] == n - 1 {
                assert_eq!(st.folded(), n, "far to near folds every frame as it comes");
            }
            let out = st.finish(&mut |_, _, _| {}).unwrap();
            assert_eq!(bits(&out.depth_m), bits(&batch.depth_m), "{order:?}");
            assert_eq!(bits(&out.confidence), bits(&batch.confidence), "{order:?}");
            assert_eq!(bits(&out.allfocus), bits(&batch.allfocus), "{order:?}");
            assert_eq!(out.registration, batch.registration, "{order:?}");
        }
    }

    #[test]
    fn a_missing_twice_given_or_misfit_frame_is_an_error() {
        let s = render(4, false);
        let g = s.source.geometry().clone();
        let mut st = DirectStream::new(g.clone(), &Params::default()).unwrap();
        st.push(3, s.source.load(3).unwrap()).unwrap();
        assert!(matches!(
            st.push(3, s.source.load(3).unwrap()),
            Err(ReconstructError::Frame { index: 3, .. })
        ));
        assert!(matches!(
            st.push(9, s.source.load(2).unwrap()),
            Err(ReconstructError::Frame { index: 9, .. })
        ));
        let small = Image::from_u16(8, 8, 3, vec![0; 8 * 8 * 3]).unwrap();
        assert!(matches!(
            st.push(2, small),
            Err(ReconstructError::Frame { index: 2, .. })
        ));
        assert!(matches!(
            st.finish(&mut |_, _, _| {}),
            Err(ReconstructError::Frame { index: 0, .. })
        ));
        let lf = Params {
            method: Method::Lightfield,
            ..Params::default()
        };
        assert!(matches!(
            DirectStream::new(g, &lf),
            Err(ReconstructError::Param(_))
        ));
    }
}
