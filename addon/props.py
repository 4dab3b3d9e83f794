"""Scene settings (saved with the .blend) and the runtime job state (window manager, not saved)."""

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

DEVICE_ITEMS = [
    ("PREFS", "Preferences", "Use the device chosen in the add-on preferences"),
    ("auto", "Auto", "CUDA if available, else Apple Metal, else CPU"),
    ("cpu", "CPU", "Run on the processor (slow for stages 1-2)"),
    ("cuda", "CUDA", "NVIDIA GPU"),
    ("mps", "Metal", "Apple GPU"),
]

PREVIEW_ITEMS = [
    ("depth", "Depth", "Start-view depth of the coarse mesh (control for stage 1)"),
    ("single", "Image", "Stage 1: the single-view image"),
    ("normals", "Normals", "Stage 2: the six generated normal views"),
    ("rgb", "Colour", "Stage 2: the six generated colour views"),
    ("masks", "Masks", "Stage 2: the six foreground masks"),
    (
        "consistency",
        "Checks",
        "The masks' cross-view check: grey mask, red where no other view explains it, blue where it misses "
        "what the other views and the coarse mesh show, a red frame on a distrusted view",
    ),
    ("coarse", "Coarse", "The six normal renders of the coarse mesh"),
    (
        "targets",
        "Targets",
        "With a region: the six normal views stage 3 fits, generated inside the region's projection and "
        "the coarse mesh's own outside, blended over the band",
    ),
]


REGION_ITEMS = [
    ("NONE", "Whole", "Refine the whole coarse shape"),
    ("GROUP", "Vertex group", "Refine only the vertex group chosen below (its weights blend the steps)"),
    ("SELECTION", "Use selection", "Refine only the faces selected in Edit Mode"),
]


class MeshRefineSettings(bpy.types.PropertyGroup):
    prompt: StringProperty(name="Prompt", description="What the refined object is, e.g. 'a cute mouse'", default="")
    negative_prompt: StringProperty(name="Negative", description="What to avoid in the generated images", default="")
    seed: IntProperty(name="Seed", description="Random seed; the same seed gives the same result", default=0, min=0)
    single_control: FloatProperty(
        name="Single-view control",
        subtype="PERCENTAGE",
        min=0.0,
        max=100.0,
        default=100.0,
        precision=0,
        description="Share of stage 1's denoising steps guided by the coarse depth (100% follows the shape closely)",
    )
    single_preset: EnumProperty(
        name="Image preset",
        default="standard",
        description="How stage 1 makes the image ('Preview image', 'Run all')",
        items=[
            ("standard", "Standard", "Stable Diffusion 1.5 in 20 steps with guidance 7.5: the final image"),
            ("fast", "Fast", "LCM-LoRA in 4 steps without guidance: a quick preview (about 1/10 of the denoising)"),
        ],
    )
    multiview_control: FloatProperty(
        name="Multi-view control",
        subtype="PERCENTAGE",
        min=0.0,
        max=100.0,
        default=50.0,
        precision=0,
        description="Share of stage 2's denoising steps guided by the coarse normals (30-75% works best; "
        "0% is plain Wonder3D, 100% reproduces the coarse shape)",
    )
    iterations: IntProperty(
        name="Iterations",
        description="Refinement steps of stage 3 (the paper uses 2000)",
        default=2000,
        min=1,
        soft_max=5000,
    )
    texture: BoolProperty(
        name="Texture",
        description="Also texture the result from the six colour views (Run all, Refine toward reference)",
        default=False,
    )
    start_view: EnumProperty(
        name="Start view",
        default="OBJECT",
        items=[
            ("OBJECT", "Object front", "The active object's front axis"),
            ("VIEW", "Current view", "The 3D viewport's azimuth when the job starts"),
        ],
    )
    front_axis: EnumProperty(
        name="Front axis",
        default="-Y",
        description="The active object's local axis that points out of its front",
        items=[("-Y", "-Y", "Blender's front"), ("+Y", "+Y", ""), ("+X", "+X", ""), ("-X", "-X", "")],
    )
    device: EnumProperty(name="Device", items=DEVICE_ITEMS, default="PREFS")
    # No update= or poll= callback: the bpy 4.2 module crashes at exit once any property has a Python
    # callback (addon/compat.py); selection.reference_triangles refuses what is not geometry instead.
    # A deleted object clears the pointer by itself.
    reference: PointerProperty(
        name="Reference",
        type=bpy.types.Object,
        description="A detailed object to refine the selection toward ('Refine toward reference'): "
        "Blender renders its normals and masks as stage 3's targets, so no model weights are needed",
    )
    job_dir: StringProperty(
        name="Job folder",
        subtype="DIR_PATH",
        default="",
        description="Where job folders go (empty: 'meshrefine_jobs' next to the .blend, "
        "or the temporary folder for an unsaved file)",
    )
    hide_coarse: BoolProperty(
        name="Hide coarse objects",
        default=False,
        description="Hide the selected coarse objects when the result is added",
    )
    # No update= callback: the UI redraws on a property change anyway, and an EnumProperty with one makes
    # Blender 4.2 crash at exit after the extension is uninstalled (docs/addon.md, Blender versions).
    preview: EnumProperty(name="Show", items=PREVIEW_ITEMS, default="single")
    # localized refinement (docs/refine.md "Localized refinement"): read when a run starts (selection.py)
    region_mode: EnumProperty(
        name="Region",
        description="Which part of the coarse objects may change; the rest keeps its geometry exactly",
        items=REGION_ITEMS,
        default="NONE",
    )
    region_group: StringProperty(
        name="Vertex group",
        description="The vertex group (weights 0-1) of the coarse objects to refine; the rest stays as it is",
        default="",
    )
    # image-guided stage 1 (docs/multiview.md "Your own picture"): read when a run starts (addon/guide_image.py)
    guide_image: PointerProperty(
        name="Picture",
        type=bpy.types.Image,
        description="Your picture of the object instead of stage 1's generated image: fitted onto the "
        "start view's silhouette (a transparent background is used as the mask, else it is cut out)",
    )
    guide_image_file: StringProperty(
        name="Picture file",
        subtype="FILE_PATH",
        default="",
        description="An image file to use as the picture when no Blender image is chosen",
    )
    decimate_faces: IntProperty(
        name="Decimate to", default=50_000, min=100, description="Target triangle count of 'Decimate a copy'"
    )


class MeshRefineState(bpy.types.PropertyGroup):
    """What the panel shows about the current or last job (runtime only)."""

    running: BoolProperty(default=False)
    stage: StringProperty(default="")
    step: IntProperty(default=0)
    total: IntProperty(default=0)
    progress: FloatProperty(default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    message: StringProperty(default="")
    status: StringProperty(default="")  # done | error | cancelled | ''
    error: StringProperty(default="")
    hint: StringProperty(default="")
    error_kind: StringProperty(default="")  # e.g. HugeMeshError → offer decimation
    job_path: StringProperty(default="")
    #: the picture the job's last stage-1 run used (guide_image.identity): its fit and warnings are
    #: shown as the last run's once the panel names another
    picture: StringProperty(default="")
    base_name: StringProperty(default="")
    result_object: StringProperty(default="")
    images_prefix: StringProperty(default="")


CLASSES = (MeshRefineSettings, MeshRefineState)


_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)


def register() -> None:
    _register_classes()
    bpy.types.Scene.meshrefine = bpy.props.PointerProperty(type=MeshRefineSettings)
    bpy.types.WindowManager.meshrefine_state = bpy.props.PointerProperty(type=MeshRefineState)


def unregister() -> None:
    del bpy.types.WindowManager.meshrefine_state
    del bpy.types.Scene.meshrefine
    _unregister_classes()
