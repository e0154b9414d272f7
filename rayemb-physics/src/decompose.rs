//! Material decomposition of a CT: each voxel's Hounsfield units as partial densities of air,
//! lung, fat, soft tissue and cortical bone (DeepDRR's idea, with a continuous bone fraction in
//! place of a hard threshold), and the body beyond the CT's scanned range.

use nalgebra::{Matrix4, Vector4};
use rayemb_drr::{LabelMap, Siddon, Volume};
use rayemb_geom::Camera;
use rayemb_image::Image;
use serde::{Deserialize, Serialize};

use crate::error::{PhysicsError, check_range};
use crate::material::Material;

/// How Hounsfield units become materials.
///
/// [`Body`](Self::Body) (the default): below `air_below_hu` air, below `lung_below_hu` lung,
/// below `fat_below_hu` fat, then soft tissue; above `bone_from_hu` the voxel is a mixture of
/// soft tissue and cortical bone whose bone share grows linearly up to `cortical_hu`, where it is
/// all bone (denser bone still scales its density). Densities follow the HU: `1 + HU / 1000`
/// g/cm³ below the bone range, which is what the HU measure (attenuation relative to water).
/// [`Water`](Self::Water): every voxel water at density `max(0, 1 + HU / 1000)`, whose
/// monochromatic projection is the physical [`rayemb_drr::HuConversion`]'s DRR.
///
/// ```
/// use rayemb_physics::{Decomposition, Material};
/// let d = Decomposition::default();
/// let (m, rho, bone) = d.voxel(-500.0);          // lung
/// assert_eq!((m, bone), (Material::Lung, 0.0));
/// assert!((rho - 0.5).abs() < 1e-6);
/// let (m, _, bone) = d.voxel(3000.0);            // dense cortical bone, all bone
/// assert_eq!(m, Material::SoftTissue);
/// assert!(bone > Material::CorticalBone.density() as f32);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Decomposition {
    /// Air, lung, fat, soft tissue and bone.
    Body {
        /// HU below which a voxel is air. Default -900.
        air_below_hu: f32,
        /// HU below which a voxel is lung. Default -250.
        lung_below_hu: f32,
        /// HU below which a voxel is fat. Default -30.
        fat_below_hu: f32,
        /// HU from which bone mixes in. Default 60 (soft tissue's HU).
        bone_from_hu: f32,
        /// HU of pure cortical bone. Default 1600 (cortical bone's attenuation relative to
        /// water's near 70 keV, a C-arm beam's mean energy).
        cortical_hu: f32,
    },
    /// Water at the HU's density.
    Water,
}

impl Default for Decomposition {
    fn default() -> Self {
        Decomposition::Body {
            air_below_hu: -900.0,
            lung_below_hu: -250.0,
            fat_below_hu: -30.0,
            bone_from_hu: 60.0,
            cortical_hu: 1600.0,
        }
    }
}

/// The base materials of [`MaterialCt`]'s channels, in channel order; cortical bone is the last
/// channel.
pub const BODY_MATERIALS: [Material; 5] =
    [Material::Air, Material::Lung, Material::Adipose, Material::SoftTissue, Material::CorticalBone];

impl Decomposition {
    /// One voxel: its base material, the base's partial density and cortical bone's (g/cm³).
    ///
    /// See [`Decomposition`] for an example.
    pub fn voxel(&self, hu: f32) -> (Material, f32, f32) {
        match *self {
            Decomposition::Water => (Material::Water, (1.0 + hu / 1000.0).max(0.0), 0.0),
            Decomposition::Body { air_below_hu, lung_below_hu, fat_below_hu, bone_from_hu, cortical_hu } => {
                let rho = (1.0 + hu / 1000.0).max(Material::Air.density() as f32);
                if hu < air_below_hu {
                    (Material::Air, rho, 0.0)
                } else if hu < lung_below_hu {
                    (Material::Lung, rho, 0.0)
                } else if hu < fat_below_hu {
                    (Material::Adipose, rho, 0.0)
                } else if hu <= bone_from_hu {
                    (Material::SoftTissue, rho, 0.0)
                } else {
                    // A mixture by volume of tissue at bone_from_hu and bone at cortical_hu whose
                    // HU is the voxel's; above cortical_hu, bone denser in proportion.
                    let f = ((hu - bone_from_hu) / (cortical_hu - bone_from_hu)).clamp(0.0, 1.0);
                    let tissue = (1.0 + bone_from_hu / 1000.0) * Material::SoftTissue.density() as f32 / 1.06;
                    let bone = Material::CorticalBone.density() as f32
                        * ((1.0 + hu / 1000.0) / (1.0 + cortical_hu / 1000.0)).max(1.0);
                    (Material::SoftTissue, (1.0 - f) * tissue, f * bone)
                }
            }
        }
    }

    /// The base materials this decomposition labels voxels with, in channel order (bone is
    /// the extra channel [`MaterialCt`] adds).
    pub fn base_materials(&self) -> Vec<Material> {
        match self {
            Decomposition::Water => vec![Material::Water],
            Decomposition::Body { .. } => BODY_MATERIALS[..4].to_vec(),
        }
    }

    fn check(&self) -> Result<(), PhysicsError> {
        if let Decomposition::Body { air_below_hu, lung_below_hu, fat_below_hu, bone_from_hu, cortical_hu } = *self {
            let t = [air_below_hu, lung_below_hu, fat_below_hu, bone_from_hu, cortical_hu];
            if t.iter().any(|v| !v.is_finite()) || t.windows(2).any(|w| w[0] >= w[1]) {
                return Err(PhysicsError::InvalidParameter {
                    what: "decomposition thresholds",
                    reason: format!("{t:?} must be finite and increasing"),
                });
            }
        }
        Ok(())
    }
}

/// One block of material voxels on one grid: the base material's label and partial density,
/// and cortical bone's partial density (g/cm³).
#[derive(Debug, Clone)]
struct Part {
    labels: LabelMap,
    base: Volume<f32>,
    bone: Volume<f32>,
}

/// A CT decomposed into materials, ready for polychromatic projection: the CT's voxels and,
/// optionally, the body beyond its scanned range (the CT's end slices continued along the
/// patient's long axis), since a C-arm's field sees abdomen and thighs where a short CT ends.
///
/// ```
/// use rayemb_drr::Phantom;
/// use rayemb_geom::{CArmPose, Camera, Detector};
/// use rayemb_physics::{Decomposition, MaterialCt};
/// let phantom = Phantom::builder().dims([32, 32, 32]).build()?;
/// let ct = MaterialCt::new(phantom.hu(), Decomposition::default())?;
/// let camera = Camera::new(Detector::square(16, 300.0, 1020.0)?, CArmPose::ap(850.0, ct.center()).world_to_camera());
/// let channels = ct.render(&camera)?;
/// assert_eq!(channels.len(), ct.materials().len()); // air, lung, fat, soft tissue, bone
/// assert!(channels[4].max() > 0.0);                // the phantom's bones
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone)]
pub struct MaterialCt {
    parts: Vec<Part>,
    materials: Vec<Material>,
    center: nalgebra::Point3<f64>,
}

impl MaterialCt {
    /// Decomposes a CT in HU.
    ///
    /// Errors: non-finite voxels, thresholds that are not increasing.
    pub fn new(hu: &Volume<f32>, decomposition: Decomposition) -> Result<Self, PhysicsError> {
        decomposition.check()?;
        hu.check_finite()?;
        let base_materials = decomposition.base_materials();
        let index = |m: Material| base_materials.iter().position(|x| *x == m).unwrap_or(0) as u16;
        let n = hu.len();
        let (mut labels, mut base, mut bone) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
        for &v in hu.data() {
            let (m, rho, b) = decomposition.voxel(v);
            labels.push(index(m));
            base.push(rho);
            bone.push(b);
        }
        let affine = *hu.voxel_to_world();
        let part = Part {
            labels: Volume::new(hu.dims(), labels, affine)?,
            base: Volume::new(hu.dims(), base, affine)?,
            bone: Volume::new(hu.dims(), bone, affine)?,
        };
        let mut materials = base_materials;
        materials.push(Material::CorticalBone);
        Ok(Self { parts: vec![part], materials, center: hu.center() })
    }

    /// The materials of [`render`](Self::render)'s channels, in order.
    pub fn materials(&self) -> &[Material] {
        &self.materials
    }

    /// The CT's centre (CT world, mm): where a view's isocentre usually is.
    pub fn center(&self) -> nalgebra::Point3<f64> {
        self.center
    }

    /// Continues the body `extent_mm` beyond both ends of the CT along the voxel axis closest
    /// to the patient's long (world z, superior) axis: the mean of the `average_slices` end
    /// slices, at half the in-plane resolution, repeated. Errors: a CT already extended, a
    /// non-positive or non-finite extent, or fewer slices than `average_slices`.
    ///
    /// ```
    /// use rayemb_drr::Phantom;
    /// use rayemb_geom::{CArmPose, Camera, Detector};
    /// use rayemb_physics::{Decomposition, MaterialCt};
    /// let hu = Phantom::builder().dims([32, 32, 32]).field_mm(120.0).build()?.hu().clone();
    /// let ct = MaterialCt::new(&hu, Decomposition::default())?;
    /// let longer = ct.clone().with_body_extension(100.0, 3)?;
    /// // A lateral view along the long axis' edge: the extension adds tissue beyond the CT.
    /// let camera = Camera::new(Detector::square(32, 400.0, 1020.0)?, CArmPose::new(1.57, 0.0, 0.0, 850.0, ct.center()).world_to_camera());
    /// let (a, b) = (ct.render(&camera)?, longer.render(&camera)?);
    /// assert!(b[3].data().iter().sum::<f32>() > 1.2 * a[3].data().iter().sum::<f32>());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn with_body_extension(mut self, extent_mm: f64, average_slices: usize) -> Result<Self, PhysicsError> {
        check_range("body extension (mm)", extent_mm, 1e-3, 5000.0)?;
        if self.parts.len() != 1 {
            return Err(PhysicsError::InvalidParameter {
                what: "body extension",
                reason: "the CT is already extended".into(),
            });
        }
        let ct = &self.parts[0];
        let affine = *ct.base.voxel_to_world();
        // The voxel axis most aligned with world z.
        let axis = (0..3).max_by(|a, b| affine[(2, *a)].abs().total_cmp(&affine[(2, *b)].abs())).unwrap_or(2);
        let dims = ct.base.dims();
        if average_slices == 0 || dims[axis] < average_slices {
            return Err(PhysicsError::InvalidParameter {
                what: "body extension",
                reason: format!("{average_slices} slices to average, the CT has {}", dims[axis]),
            });
        }
        let step = affine.fixed_view::<3, 1>(0, axis).norm();
        let near = extension(ct, axis, false, average_slices, extent_mm, step)?;
        let far = extension(ct, axis, true, average_slices, extent_mm, step)?;
        self.parts.push(near);
        self.parts.push(far);
        Ok(self)
    }

    /// The channels' areal densities along every pixel's ray (g/cm³ × mm), one image per
    /// [`materials`](Self::materials) entry, summed over the CT and its extensions.
    pub fn render(&self, camera: &Camera) -> Result<Vec<Image>, PhysicsError> {
        let nb = self.materials.len() - 1;
        let mut out: Option<Vec<Image>> = None;
        for part in &self.parts {
            let ch = Siddon::default().render_materials(&part.labels, &part.base, &part.bone, nb, camera)?;
            out = Some(match out {
                None => ch,
                Some(mut acc) => {
                    for (a, c) in acc.iter_mut().zip(&ch) {
                        a.data_mut().iter_mut().zip(c.data()).for_each(|(a, c)| *a += c);
                    }
                    acc
                }
            });
        }
        out.ok_or_else(|| PhysicsError::InvalidParameter { what: "material CT", reason: "no voxels".into() })
    }
}

/// The slab continuing `ct` beyond one end (`far`: the last slices) along `axis`.
fn extension(
    ct: &Part,
    axis: usize,
    far: bool,
    average: usize,
    extent_mm: f64,
    step: f64,
) -> Result<Part, PhysicsError> {
    let dims = ct.base.dims();
    let (a1, a2) = ((axis + 1) % 3, (axis + 2) % 3);
    // In-plane halved (at least one voxel); along the axis, slabs of up to 4 mm.
    let (n1, n2) = (dims[a1].div_ceil(2), dims[a2].div_ceil(2));
    let thickness = step.max(4.0).min(extent_mm);
    let n_slabs = (extent_mm / thickness).ceil().max(1.0) as usize;
    let slices: Vec<usize> = if far { (dims[axis] - average..dims[axis]).collect() } else { (0..average).collect() };
    let mut sum_base = vec![0f64; n1 * n2];
    let mut sum_bone = vec![0f64; n1 * n2];
    let mut votes = vec![[0u32; 8]; n1 * n2];
    let mut count = vec![0u32; n1 * n2];
    let mut ijk = [0usize; 3];
    for &s in &slices {
        for i1 in 0..dims[a1] {
            for i2 in 0..dims[a2] {
                ijk[axis] = s;
                ijk[a1] = i1;
                ijk[a2] = i2;
                let idx = ct.base.index(ijk[0], ijk[1], ijk[2]);
                let o = (i1 / 2) + n1 * (i2 / 2);
                sum_base[o] += ct.base.data()[idx] as f64;
                sum_bone[o] += ct.bone.data()[idx] as f64;
                votes[o][(ct.labels.data()[idx] as usize).min(7)] += 1;
                count[o] += 1;
            }
        }
    }
    // Smoothed in-plane: the body beyond the scan continues the end slices' shape but not their
    // every detail, which repeated slab after slab would draw as streaks along the axis.
    let mean =
        |sum: &[f64]| -> Vec<f32> { sum.iter().zip(&count).map(|(s, c)| (s / (*c).max(1) as f64) as f32).collect() };
    let mean_base = rayemb_image::gaussian_blur(&mean(&sum_base), n2, n1, 1.5);
    let mean_bone = rayemb_image::gaussian_blur(&mean(&sum_bone), n2, n1, 1.5);
    let mut out_dims = [0usize; 3];
    out_dims[axis] = n_slabs;
    out_dims[a1] = n1;
    out_dims[a2] = n2;
    let total = n_slabs * n1 * n2;
    let (mut labels, mut base, mut bone) = (vec![0u16; total], vec![0f32; total], vec![0f32; total]);
    let strides = [1, out_dims[0], out_dims[0] * out_dims[1]];
    for k in 0..n_slabs {
        for i1 in 0..n1 {
            for i2 in 0..n2 {
                let o = i1 + n1 * i2;
                let idx = k * strides[axis] + i1 * strides[a1] + i2 * strides[a2];
                base[idx] = mean_base[o];
                bone[idx] = mean_bone[o];
                labels[idx] = votes[o].iter().enumerate().max_by_key(|(_, v)| **v).map_or(0, |(l, _)| l as u16);
            }
        }
    }
    // Affine: in-plane voxels twice as large, centred on their 2 x 2 blocks; along the axis,
    // slabs of `thickness` mm starting at the CT's end face.
    let a = *ct.base.voxel_to_world();
    let col = |j: usize| Vector4::new(a[(0, j)], a[(1, j)], a[(2, j)], 0.0);
    let dir = col(axis) / step;
    let mut m = Matrix4::<f64>::identity();
    m.set_column(a1, &(col(a1) * 2.0));
    m.set_column(a2, &(col(a2) * 2.0));
    m.set_column(axis, &(dir * thickness));
    // Voxel (0, 0, 0) of the extension: world of CT voxel (0.5, 0.5) in-plane, and along the
    // axis half a slab beyond the end face.
    let mut origin_vox = [0.0f64; 3];
    origin_vox[a1] = 0.5;
    origin_vox[a2] = 0.5;
    let along = if far {
        (dims[axis] as f64 - 0.5) * step + 0.5 * thickness
    } else {
        -0.5 * step - 0.5 * thickness - (n_slabs as f64 - 1.0) * thickness
    };
    let o = a * Vector4::new(origin_vox[0], origin_vox[1], origin_vox[2], 1.0) + dir * along;
    m.set_column(3, &Vector4::new(o[0], o[1], o[2], 1.0));
    Ok(Part {
        labels: Volume::new(out_dims, labels, m)?,
        base: Volume::new(out_dims, base, m)?,
        bone: Volume::new(out_dims, bone, m)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bone_share_is_continuous_and_the_hu_are_kept() {
        let d = Decomposition::default();
        // Continuity of the total density across the bone onset.
        let (_, a, b) = d.voxel(60.0);
        let (_, c, e) = d.voxel(60.5);
        assert!(((a + b) - (c + e)).abs() < 0.01, "{a}+{b} vs {c}+{e}");
        // Monotone in HU, and all bone at the cortical HU.
        let mut last = 0.0;
        for hu in (-1000..3000).step_by(25) {
            let (_, r, b) = d.voxel(hu as f32);
            assert!(r + b >= last - 1e-6, "{hu}");
            last = r + b;
        }
        let (_, r, b) = d.voxel(1600.0);
        assert!(r.abs() < 1e-6 && (b - 1.92).abs() < 1e-6);
        assert!(
            Decomposition::Body {
                air_below_hu: 0.0,
                lung_below_hu: -1.0,
                fat_below_hu: 1.0,
                bone_from_hu: 2.0,
                cortical_hu: 3.0
            }
            .check()
            .is_err()
        );
    }
}
