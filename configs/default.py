"""The CPU default: simulated fabrics, a small TacMAE, sized so that the whole protocol
(`tacmae experiment`) finishes in about 19 minutes on 2 CPU cores (6.5 of them simulate the data).

    tacmae experiment --config configs/default.py --workdir runs/default
    tacmae pretrain --config configs/default.py --workdir runs/pretrain

Cut against the paper's scale (configs/paper.py): 20 simulated classes instead of 118 real
fabrics, 64x64 images, a 3-block 96-wide encoder, 300 steps of batch 32, 2 seeds per
variant, 4 sweep ratios with one seed each, lighter CNN baselines (one conv per block).
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.name = "default"

    c.model = m = ml_collections.ConfigDict()
    m.variant = "tacmae"  # tacmae (rec + ce) | mae (rec only) | vit (ce only, all patches)
    m.patch_size = 8  # 64x64 images -> 8x8 = 64 patches
    m.enc_dim = 96  # encoder width
    m.enc_depth = 3  # encoder blocks
    m.enc_heads = 3  # encoder attention heads
    m.dec_dim = 64  # decoder width
    m.dec_depth = 1  # decoder blocks
    m.dec_heads = 4  # decoder attention heads
    m.mlp_ratio = 4.0  # MLP hidden width / model width
    m.head_hidden = 96  # width of the classification head's hidden layer
    # The paper's text puts a ReLU after the logits too ("each layer followed by a ReLU").
    # Measured here: with it, the logits of a 20-class head clamp to 0 early and the whole
    # network gets zero gradient (ce stuck at ln 20). So off by default; True is faithful.
    m.head_final_relu = False
    m.mask_ratio = 0.7  # share of patches hidden from the encoder
    m.norm_pix_loss = True  # per-patch normalised targets: texture, not the static background
    m.lambda_rec = 1.0  # weight of the masked reconstruction loss
    m.lambda_ce = 0.01  # weight of the head's cross-entropy
    m.compute_dtype = "float32"  # float32 | bfloat16 (bf16 dots, f32 accumulation) | auto
    m.ops = "fused"  # fused (hand-written VJPs of GELU/softmax/LayerNorm) | stock (jax.nn)
    m.param_init = "fast"  # fast (one vmapped draw of flax's values) | flax (Module.init)
    m.pixel_mean = 0.5  # encoder input: (image - pixel_mean) / pixel_std
    m.pixel_std = 0.07  # about the std of background-subtracted frames

    c.data = d = ml_collections.ConfigDict()
    d.dir = ""  # prepared data set; empty: simulate with taxim into <workdir>/data
    d.image_size = (64, 64)  # (H, W) model input
    d.channels = 3  # RGB tactile frames
    d.normalize = "diff"  # raw RGB in [0, 1] | diff: clip(frame - reference + 0.5, 0, 1)
    d.fit = "crop"  # crop frames to the aspect of image_size, then resize | stretch
    d.augment = True  # flips and small crops during pretraining
    d.prefetch = 2  # batches prepared ahead in a background thread
    d.synth = s = ml_collections.ConfigDict()
    s.num_classes = 20  # fabric texture classes
    s.events_per_class = 96  # presses per class: >= 400 partial-test frames (about 2.3 a press)
    s.partial_event_fraction = 0.25  # presses where only part of the field is reachable
    s.frames_per_event = 12  # frames per press, deeper each frame
    s.render_hw = (120, 160)  # taxim render size (H, W) before resizing to image_size
    s.calibration = "gelsight"  # gelsight (domed gel) | gelsight_mini (flat gel)
    s.max_depth_mm = 2.5  # deepest press, mm past the first touch
    s.contact_scale = 0.05  # taxim contact_scale (its default 0.4 shrinks the rendered contact)
    s.shadow = False  # taxim shadows (about 3x slower)
    s.markers = True  # draw the gel's marker dots
    s.noise = True  # sensor noise (1/f, fixed pattern, gain, offset)
    s.jitter = 1.0  # per-sample texture jitter (pitch, angle, relief); 0 = identical samples
    s.render_batch = 16  # frames per taxim call
    s.seed = 0  # simulation seed
    d.contact = ct = ml_collections.ConfigDict()
    ct.work_width = 128  # frames resized to this width for detection; sizes below at it
    ct.marker_contrast = 0.3  # marker dots (this much darker than around) are ignored; 0: off
    ct.drift_fit = True  # remove a fitted gain, offset and gradient between reference and frame
    ct.highpass = 3.0  # Gaussian sigma splitting the difference into smooth part and texture
    ct.smooth_weight = 0.13  # x the weak smooth part, subtracted (a gel bent beside a contact)
    ct.bend = 12.0  # smooth part above this many floors: no bend penalty on the texture
    ct.smooth_peak = 8.0  # smooth contact (ball, can, punch): a region peaking above this
    ct.smooth_floor = 4.0  # ... of connected shading above this many floors
    ct.smooth_rel = 0.5  # ... its pixels above this share of the peak (nearby: below)
    ct.smooth_local = 0  # peak within this radius (an unevenly lit field); 0: the region's
    ct.smooth_texture = 2.0  # x the texture above the floor, added to the shading
    ct.smooth_gate = 2.5  # a smooth-contact pixel has texture above this many floors
    ct.smooth_close = 2  # closing radius of the smooth contact
    ct.smooth_erode = 0  # erosion radius of the smooth contact
    ct.rim_hole = 3.0  # a low-shading hole this deep (px) inside a rim is a flat face
    ct.rim_grow = 2  # the face reaches this far (px) into its rim
    ct.blur = 11  # box blur of |frame - reference|
    ct.floor_quantile = 0.25  # noise floor: this quantile of the textured evidence map
    ct.min_floor = 0.002  # noise floor at least this (0-1 scale: half a grey level)
    ct.threshold = 1.8  # contact threshold in noise floors (calibrated on taxim truth)
    ct.seed_factor = 3.5  # a region must exceed seed_factor * threshold somewhere
    ct.open_kernel = 5  # morphological opening size
    ct.erode = 5  # erosion radius after the opening
    ct.close_radius = 9  # closing radius bridging gaps between touching threads
    ct.min_area_fraction = 0.002  # drop contours smaller than this share of the field
    d.select = sel = ml_collections.ConfigDict()
    sel.adequate_min = 0.5  # adequate contact: fraction > this
    sel.partial_min = 0.1  # partial contact: fraction in [partial_min, partial_max]
    sel.partial_max = 0.4
    sel.partial_per_event = 3  # partial frames drawn per press
    sel.split = (0.7, 0.2, 0.1)  # train/val/test by press, stratified by class
    sel.seed = 0  # selection and split seed

    c.opt = o = ml_collections.ConfigDict()
    o.base_lr = 4e-3  # lr = base_lr * batch_size / 256 = 5e-4 (short runs on small data)
    o.min_lr = 1e-6  # floor of the cosine schedule
    o.warmup_steps = 30  # linear warmup, per step
    o.weight_decay = 0.05  # AdamW decay, not on biases, norms, tokens, position embeddings
    o.b1 = 0.9
    o.b2 = 0.95
    o.clip_norm = 0.0  # global-norm gradient clipping; 0 disables

    c.train = t = ml_collections.ConfigDict()
    t.batch_size = 32
    t.steps = 300  # optimizer steps (about 2 epochs of the default adequate train split)
    t.seed = 0  # init, masking and data-order seed
    t.log_every = 20  # steps between metric lines
    t.ckpt_every = 100  # steps between checkpoints
    t.keep_checkpoints = 3  # checkpoints kept
    t.cpu_compile = "o1"  # o1 (LLVM -O1 on CPUs: faster compiles) | stock (XLA's default)

    c.eval = e = ml_collections.ConfigDict()
    e.batch_size = 256  # feature-extraction batch
    e.probe_epochs = 100  # linear-probe epochs
    e.probe_lr = 0.1  # linear-probe learning rate
    e.probe_weight_decay = 0.0  # linear-probe weight decay
    # headline input mode of the verdicts; both are reported: all (every patch, the paper's
    # uncorrupted images) | contact (the detected contact region only)
    e.input = "all"

    c.baseline = b = ml_collections.ConfigDict()
    b.widths = (16, 32, 64)  # channels of the VGG-style conv blocks
    b.hidden = 64  # feature width before the classifier
    b.lr = 1e-3  # AdamW learning rate
    b.weight_decay = 1e-4
    b.steps = 0  # 0: as many steps as train.steps
    b.pixel_mean = 0.5  # the CNNs' input standardisation: the same as the encoder's (model.*)
    b.pixel_std = 0.07

    c.experiment = x = ml_collections.ConfigDict()
    x.variants = ("tacmae", "mae", "vit")  # Table I: TacMAE and its two ablations
    x.baselines = ("yuan", "cao")  # Table II: the CNN baselines
    x.seeds = 2  # replicates per variant (mean +- std; the paper used 3)
    x.vmap_seeds = True  # replicates in one compiled program (vmapped train step)
    x.sweep_ratios = (0.1, 0.5, 0.7, 0.9)  # TacMAE mask-ratio sweep (0.7 reuses the main run)
    x.sweep_seeds = 1  # replicates per sweep point
    x.recon_ratios = (0.1, 0.7, 0.9)  # reconstruction figure
    x.transfer = False  # also run the object-transfer study below (tacmae transfer)
    x.oracle = True  # the ceiling: the same ViT trained on partial-contact train, seeds as above

    # The object-transfer study (the paper's YCB table): six simulated objects, whole-model
    # fine-tuning on their full-contact presses, 12 partial touches per object to recognise.
    c.transfer = tr = ml_collections.ConfigDict()
    tr.objects = (  # any of tacmae_jax.config.OBJECTS
        "abrasive_sponge",
        "tomato_soup_can",
        "tuna_fish_can",
        "baseball",
        "spatula",
        "metal_plate",
    )
    tr.events_per_object = 12  # full-contact presses per object (split 7:2:1 by event)
    tr.frames_per_event = 8  # frames per press
    tr.attempts = 12  # partial touches per object (the paper: 12)
    tr.attempt_fraction = 0.115  # mean share of the field a touch reaches (the paper: 11.5%)
    tr.attempt_spread = 0.04  # touches reach attempt_fraction +- this
    tr.shift_mm = 3.0  # the touch location moves by up to this between attempts (paper: ~3 mm)
    tr.seed = 1  # object simulation seed
    tr.steps = 200  # fine-tuning steps per model
    tr.batch_size = 32
    tr.lr = 5e-4  # peak AdamW lr: warmup, then cosine to 1% of it
    tr.warmup_steps = 20
    tr.weight_decay = 0.05
    tr.layer_decay = 0.75  # ViT layer-wise lr decay as in the reference MAE fine-tuning; 1: off
    tr.mask_ratio = 0.0  # random masking while fine-tuning TacMAE (0: all patches)
    tr.seeds = 2  # fine-tuning replicates (encoder seed i when the run has several)
    tr.baselines = ("yuan", "cao")  # CNNs pretrained on the fabrics, then fine-tuned

    c.parallel = par = ml_collections.ConfigDict()
    par.data_devices = -1  # devices on the data axis; -1: all (one CPU device by default)
    par.fsdp = False  # shard params/optimizer state FSDP-style instead of replicating
    par.distributed = False  # several processes: jax.distributed.initialize
    par.coordinator = ""  # host:port of process 0 (or $TACMAE_COORDINATOR / SLURM)
    par.num_processes = 0  # 0: from the environment
    par.process_id = -1  # -1: from the environment
    par.cpu_collectives = True  # gloo collectives for CPU processes
    return c
