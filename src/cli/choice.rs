//! The command line's spelling of the library's named choices. The pure stages define their
//! enums without any CLI derive; each gets a `clap::ValueEnum` twin here, with a one-line help
//! per value, and `From` both ways. Both conversions are exhaustive matches, so a value added
//! to a library enum fails to compile here until the command line offers it too.

use focusd::detect::config::Family as LibFamily;
use focusd::products::Product as LibProduct;
use focusd::reconstruct::register::Registration as LibRegistration;
use focusd::reconstruct::{
    FocusMeasure as LibFocusMeasure, Method as LibMethod, PeakFit as LibPeakFit,
};
use focusd::stack::init::Spacing as LibSpacing;

/// A `clap::ValueEnum` twin of a library enum: the same variants, their help, `From` both
/// ways.
macro_rules! twin {
    ($(#[doc = $tdoc:literal])* $name:ident => $lib:ident {
        $( $(#[doc = $doc:literal])* $variant:ident ),* $(,)?
    }) => {
        $(#[doc = $tdoc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
        pub enum $name {
            $( $(#[doc = $doc])* $variant ),*
        }

        impl From<$name> for $lib {
            fn from(v: $name) -> Self {
                match v {
                    $( $name::$variant => $lib::$variant ),*
                }
            }
        }

        impl From<$lib> for $name {
            fn from(v: $lib) -> Self {
                match v {
                    $( $lib::$variant => $name::$variant ),*
                }
            }
        }
    };
}

twin! {
    /// `--method`.
    Method => LibMethod {
        /// Depth from focus, straight from the stack (fast).
        Direct,
        /// The paper's path: light field (FBP + Landweber), disparity, depth.
        Lightfield,
    }
}

twin! {
    /// `--focus-measure`, `--coarse-measure`.
    FocusMeasure => LibFocusMeasure {
        /// Sum-modified-Laplacian (Nayar).
        Sml,
        /// SML of the luma smoothed by a 3×3 binomial (less pixel noise).
        SmlSmoothed,
        /// Smoothed SML minus its estimated response to noise, clamped at zero.
        SmlNoiseCorrected,
        /// The luma's energy between about 1 and 3 px of Gaussian scale.
        BandEnergy,
        /// Squared Sobel gradient magnitude.
        Tenengrad,
        /// Local grey-level variance.
        Variance,
    }
}

twin! {
    /// `--peak-fit`.
    PeakFit => LibPeakFit {
        /// Parabola through log focus measure (a Gaussian peak).
        Gaussian,
        /// Parabola through −1/focus measure (a Lorentzian peak).
        Lorentzian,
        /// Parabola through the focus measure itself.
        Parabola,
        /// V-shaped line fit (focus curves with a cusp).
        Equiangular,
        /// No refinement: the best frame's dioptres.
        None,
    }
}

twin! {
    /// `--registration`.
    Registration => LibRegistration {
        /// The optics' prediction only: the manifest's scale, else the thin lens.
        Optics,
        /// Each frame's scale and shift measured from the images.
        Image,
        /// The image estimate where trustworthy, else the optics.
        Auto,
    }
}

twin! {
    /// `--family`.
    Family => LibFamily {
        /// Megvii YOLOX, raw head `[1, N, 5+C]`.
        Yolox,
        /// Ultralytics YOLOv5 (or YOLOX with its decode): `[1, N, 5+C]`, boxes in pixels.
        Yolov5,
        /// Ultralytics YOLOv8 / YOLO11: `[1, 4+C, N]`.
        Yolov8,
        /// FastestDet: `[1, 5+C, H, W]`.
        Fastestdet,
    }
}

twin! {
    /// `--spacing`.
    Spacing => LibSpacing {
        /// Evenly in dioptres: a lens or servo stepped evenly (the usual case).
        Dioptres,
        /// Evenly in metres: a camera moved along a rail in equal steps.
        Metres,
    }
}

twin! {
    /// `--outputs`.
    Output => LibProduct {
        /// depth_m.pfm, depth_mm.png, depth_preview.png.
        Depth,
        /// allfocus.png.
        Allfocus,
        /// cloud.ply.
        Cloud,
        /// targets.json and targets/N/cloud.ply.
        Targets,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::ValueEnum;

    /// The command line's names are the library's (serde) names, in kebab case.
    fn same_names<C: ValueEnum + Copy, L: serde::Serialize + From<C>>() {
        for v in C::value_variants() {
            let cli = v.to_possible_value().map(|p| p.get_name().to_string());
            let lib = serde_json::to_value(L::from(*v))
                .ok()
                .and_then(|j| j.as_str().map(|s| s.replace('_', "-")));
            assert_eq!(cli, lib);
        }
    }

    #[test]
    fn every_twin_spells_its_values_as_the_library_does() {
        same_names::<Method, LibMethod>();
        same_names::<FocusMeasure, LibFocusMeasure>();
        same_names::<PeakFit, LibPeakFit>();
        same_names::<Registration, LibRegistration>();
        same_names::<Family, LibFamily>();
        same_names::<Spacing, LibSpacing>();
        same_names::<Output, LibProduct>();
        // The library's lists (the OpenAPI document's) hold every value.
        assert_eq!(LibMethod::ALL.len(), Method::value_variants().len());
        assert_eq!(
            LibFocusMeasure::ALL.len(),
            FocusMeasure::value_variants().len()
        );
        assert_eq!(LibPeakFit::ALL.len(), PeakFit::value_variants().len());
        assert_eq!(
            LibRegistration::ALL.len(),
            Registration::value_variants().len()
        );
        for v in FocusMeasure::value_variants() {
            assert!(LibFocusMeasure::ALL.contains(&(*v).into()));
        }
        for v in PeakFit::value_variants() {
            assert!(LibPeakFit::ALL.contains(&(*v).into()));
        }
        for v in Registration::value_variants() {
            assert!(LibRegistration::ALL.contains(&(*v).into()));
        }
        // And round trips.
        for v in FocusMeasure::value_variants() {
            assert_eq!(FocusMeasure::from(LibFocusMeasure::from(*v)), *v);
        }
    }
}
