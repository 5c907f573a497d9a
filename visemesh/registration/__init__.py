"""Face registration: the generic face (`generic_face`, `template`), its regions, rigid starts
(`rigid`), non-rigid ICP (`nonrigid`, `deformation`), the lips (`lips`, `lip_features`,
`lip_profiles`), the jaw (`jaw`), the mouth interior (`interior`, `interior_scan`,
`mouth_view`), one viseme's fit (`fit`, `params`) and its errors (`report`)."""
