/* 3D DDA (Amanatides & Woo 1987) over a uniform lattice of cubic cells of edge `size`.
 * One struct, used at two levels: bricks, then the cells of an occupied brick. */

/* Direction components this small are treated as exactly zero: their reciprocals overflow and
 * a device that flushes denormals would disagree with itself about their sign (dir = +-0). */
#define IM_DIR_EPS 1e-30f

inline float3 im_flush_dir(float3 d)
{
    return select(d, (float3)(0.0f), isless(fabs(d), (float3)(IM_DIR_EPS)));
}

typedef struct {
    int3 cell;      /* the cell the ray is in */
    int3 step;      /* +1 or -1 per axis; 0 where the direction component is +-0 */
    float3 t_max;   /* t where the ray leaves the cell through each axis's face (INFINITY: never) */
    float3 t_delta; /* t between two faces of one axis (INFINITY for a zero component) */
    float t;        /* t where the ray entered the current cell */
} im_dda_t;

/* Starts at t_enter, in the cell holding o + t_enter d clamped to [lo, hi].
 * Handles dir = +-0: that axis never steps. A ray starting exactly on a face lands in the
 * upper cell; if it moves down it leaves that cell after a zero-length segment, so every
 * cell it actually crosses is still visited in order. */
inline void im_dda_init(im_dda_t *s, im_ray_t r, float t_enter, float size, int3 lo, int3 hi)
{
    r.d = im_flush_dir(r.d);
    float3 p = r.o + r.d * t_enter;
    s->cell = clamp(convert_int3_rtn(p / size), lo, hi);
    s->t = t_enter;
    float3 inv = (float3)(1.0f) / r.d; /* +-INFINITY for +-0 components */
    float3 lower = convert_float3(s->cell) * size;
    float3 upper = lower + size;
    s->step = (int3)(r.d.x > 0.0f ? 1 : (r.d.x < 0.0f ? -1 : 0),
                     r.d.y > 0.0f ? 1 : (r.d.y < 0.0f ? -1 : 0),
                     r.d.z > 0.0f ? 1 : (r.d.z < 0.0f ? -1 : 0));
    float3 face = select(lower, upper, s->step > 0);
    s->t_max = select((face - r.o) * inv, (float3)(INFINITY), s->step == 0);
    s->t_delta = select(fabs(size * inv), (float3)(INFINITY), s->step == 0);
    /* rounding can put the first face a hair behind the start */
    s->t_max = fmax(s->t_max, (float3)(t_enter));
}

/* t where the ray leaves the current cell. */
inline float im_dda_exit(const im_dda_t *s)
{
    return fmin(s->t_max.x, fmin(s->t_max.y, s->t_max.z));
}

/* The axis (0, 1, 2) the next step crosses. Ties go to x, then y: one axis at a time, so the
 * other cells of an edge or corner crossing are visited with zero length. */
inline int im_dda_axis(const im_dda_t *s)
{
    float tx = s->t_max.x, ty = s->t_max.y, tz = s->t_max.z;
    return (tx <= ty && tx <= tz) ? 0 : (ty <= tz ? 1 : 2);
}

/* 1 when the next step leaves [lo, hi]: the current cell is the last one the DDA visits. */
inline int im_dda_last(const im_dda_t *s, int3 lo, int3 hi)
{
    int a = im_dda_axis(s);
    int c = a == 0 ? s->cell.x + s->step.x : (a == 1 ? s->cell.y + s->step.y : s->cell.z + s->step.z);
    int l = a == 0 ? lo.x : (a == 1 ? lo.y : lo.z), h = a == 0 ? hi.x : (a == 1 ? hi.y : hi.z);
    return c < l || c > h;
}

/* Moves to the next cell; returns 0 once it leaves [lo, hi]. */
inline int im_dda_step(im_dda_t *s, int3 lo, int3 hi)
{
    int a = im_dda_axis(s);
    if (a == 0) {
        s->t = s->t_max.x; s->cell.x += s->step.x; s->t_max.x += s->t_delta.x;
    } else if (a == 1) {
        s->t = s->t_max.y; s->cell.y += s->step.y; s->t_max.y += s->t_delta.y;
    } else {
        s->t = s->t_max.z; s->cell.z += s->step.z; s->t_max.z += s->t_delta.z;
    }
    return all(s->cell >= lo) && all(s->cell <= hi);
}

/* Clips the ray to the box [lo, hi] intersected with [t0, t1]; returns 0 if nothing is left.
 * Handles dir = +-0 explicitly: such an axis is no constraint if the origin lies within the
 * slab (faces included), and rules the ray out otherwise; no 0 * INFINITY NaN is formed. */
inline int im_clip_box(im_ray_t r, float3 lo, float3 hi, float *t0, float *t1)
{
    r.d = im_flush_dir(r.d);
    float3 inv = (float3)(1.0f) / r.d;
    float3 ta = (lo - r.o) * inv, tb = (hi - r.o) * inv;
    float3 tn = fmin(ta, tb), tf = fmax(ta, tb);
    int3 parallel = r.d == (float3)(0.0f);
    int3 inside = r.o >= lo && r.o <= hi;
    tn = select(tn, select((float3)(INFINITY), (float3)(-INFINITY), inside), parallel);
    tf = select(tf, select((float3)(-INFINITY), (float3)(INFINITY), inside), parallel);
    float a = fmax(*t0, fmax(tn.x, fmax(tn.y, tn.z)));
    float b = fmin(*t1, fmin(tf.x, fmin(tf.y, tf.z)));
    *t0 = a;
    *t1 = b;
    return a <= b;
}
