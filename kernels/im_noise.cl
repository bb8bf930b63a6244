/* Ken Perlin's improved noise (2002) and its fBm (FIELD.md section 3), with analytic gradients.
 *
 * The permutation is the one of Perlin's reference implementation, indexed modulo 256 (the
 * reference's doubled 512-entry table gives the same values). The lattice coordinates of the
 * local frame's origin reach the kernel from the host's float64 (noise_off) split into their
 * integer cell, modulo 256 (perlin's period), and their fraction in [0, 1), so the coordinate
 * the kernel rounds is fraction + f l^o p, a few times the local frame's extent in cells:
 * adding p to the whole coordinate (up to 256 + that) rounded to float32's ulp at 256..512,
 * 3e-5 of a cell, 8x the rounding of f l^o p itself, which made the noise the largest float32
 * error of F and flipped grazing rays. A scene far from the origin keeps full precision too.
 */

__constant uchar im_perm[256] = {
    151, 160, 137, 91, 90, 15, 131, 13, 201, 95, 96, 53, 194, 233, 7, 225,
    140, 36, 103, 30, 69, 142, 8, 99, 37, 240, 21, 10, 23, 190, 6, 148,
    247, 120, 234, 75, 0, 26, 197, 62, 94, 252, 219, 203, 117, 35, 11, 32,
    57, 177, 33, 88, 237, 149, 56, 87, 174, 20, 125, 136, 171, 168, 68, 175,
    74, 165, 71, 134, 139, 48, 27, 166, 77, 146, 158, 231, 83, 111, 229, 122,
    60, 211, 133, 230, 220, 105, 92, 41, 55, 46, 245, 40, 244, 102, 143, 54,
    65, 25, 63, 161, 1, 216, 80, 73, 209, 76, 132, 187, 208, 89, 18, 169,
    200, 196, 135, 130, 116, 188, 159, 86, 164, 100, 109, 198, 173, 186, 3, 64,
    52, 217, 226, 250, 124, 123, 5, 202, 38, 147, 118, 126, 255, 82, 85, 212,
    207, 206, 59, 227, 47, 16, 58, 17, 182, 189, 28, 42, 223, 183, 170, 213,
    119, 248, 152, 2, 44, 154, 163, 70, 221, 153, 101, 155, 167, 43, 172, 9,
    129, 22, 39, 253, 19, 98, 108, 110, 79, 113, 224, 232, 178, 185, 112, 104,
    218, 246, 97, 228, 251, 34, 242, 193, 238, 210, 144, 12, 191, 179, 162, 241,
    81, 51, 145, 235, 249, 14, 239, 107, 49, 192, 214, 31, 181, 199, 106, 157,
    184, 84, 204, 176, 115, 121, 50, 45, 127, 4, 150, 254, 138, 236, 205, 93,
    222, 114, 67, 29, 24, 72, 243, 141, 128, 195, 78, 66, 215, 61, 156, 180
};

#define IM_P(i) ((int)im_perm[(i) & 255])

inline float im_fade(float t) { return t * t * t * (t * (t * 6.0f - 15.0f) + 10.0f); }
inline float im_dfade(float t) { return 30.0f * t * t * (t * (t - 2.0f) + 1.0f); }

/* The gradient vector that Perlin's grad(hash, x, y, z) dots with (x, y, z). */
inline float3 im_gradvec(int h)
{
    h &= 15;
    float3 g = (float3)(0.0f);
    /* u = h < 8 ? x : y */
    if (h < 8) g.x = (h & 1) ? -1.0f : 1.0f;
    else       g.y = (h & 1) ? -1.0f : 1.0f;
    /* v = h < 4 ? y : (h == 12 || h == 14 ? x : z) */
    float sv = (h & 2) ? -1.0f : 1.0f;
    if (h < 4)                  g.y += sv;
    else if (h == 12 || h == 14) g.x += sv;
    else                        g.z += sv;
    return g;
}

/* The eight corner hashes of the lattice cell (X, Y, Z), in the order x-fastest. */
inline void im_hashes(int X, int Y, int Z, int h[8])
{
    int A = IM_P(X) + Y, AA = IM_P(A) + Z, AB = IM_P(A + 1) + Z;
    int B = IM_P(X + 1) + Y, BA = IM_P(B) + Z, BB = IM_P(B + 1) + Z;
    h[0] = IM_P(AA);     h[1] = IM_P(BA);
    h[2] = IM_P(AB);     h[3] = IM_P(BB);
    h[4] = IM_P(AA + 1); h[5] = IM_P(BA + 1);
    h[6] = IM_P(AB + 1); h[7] = IM_P(BB + 1);
}

/* perlin(base + t) for integer lattice coordinates base and any t (perlin has period 256). */
inline float im_perlin_at(float3 t, int3 base)
{
    float3 fl = floor(t);
    float3 x = t - fl;
    int3 L = (convert_int3(fl) + base) & 255;
    int h[8];
    im_hashes(L.x, L.y, L.z, h);
    float n[8];
    for (int k = 0; k < 8; ++k) {
        float3 d = x - (float3)((float)(k & 1), (float)((k >> 1) & 1), (float)((k >> 2) & 1));
        n[k] = dot(im_gradvec(h[k]), d);
    }
    float u = im_fade(x.x), v = im_fade(x.y), w = im_fade(x.z);
    float x00 = mix(n[0], n[1], u), x10 = mix(n[2], n[3], u);
    float x01 = mix(n[4], n[5], u), x11 = mix(n[6], n[7], u);
    return mix(mix(x00, x10, v), mix(x01, x11, v), w);
}

/* perlin(base + t) and its gradient with respect to t. */
inline float im_perlin_grad_at(float3 t, int3 base, float3 *grad)
{
    float3 fl = floor(t);
    float3 x = t - fl;
    int3 L = (convert_int3(fl) + base) & 255;
    int h[8];
    im_hashes(L.x, L.y, L.z, h);
    float3 fw = (float3)(im_fade(x.x), im_fade(x.y), im_fade(x.z));
    float3 dw = (float3)(im_dfade(x.x), im_dfade(x.y), im_dfade(x.z));
    float val = 0.0f;
    float3 g = (float3)(0.0f);
    for (int k = 0; k < 8; ++k) {
        int bx = k & 1, by = (k >> 1) & 1, bz = (k >> 2) & 1;
        float3 d = x - (float3)((float)bx, (float)by, (float)bz);
        float3 gv = im_gradvec(h[k]);
        float nk = dot(gv, d);
        /* trilinear weight of corner k in the faded coordinates, and its partials */
        float wx = bx ? fw.x : 1.0f - fw.x, wy = by ? fw.y : 1.0f - fw.y;
        float wz = bz ? fw.z : 1.0f - fw.z;
        float sx = bx ? dw.x : -dw.x, sy = by ? dw.y : -dw.y, sz = bz ? dw.z : -dw.z;
        float wk = wx * wy * wz;
        val += wk * nk;
        g += wk * gv + nk * (float3)(sx * wy * wz, wx * sy * wz, wx * wy * sz);
    }
    *grad = g;
    return val;
}

inline float im_perlin(float3 c) { return im_perlin_at(c, (int3)(0)); }
inline float im_perlin_grad(float3 c, float3 *grad)
{
    return im_perlin_grad_at(c, (int3)(0), grad);
}

/* fbm(p) = sum_o g^o perlin(f l^o p + offset), p in the local frame: per octave, noise_off
 * holds (fraction of the origin's lattice coordinates, f l^o) and (their cell mod 256, 0). */
inline float im_fbm(const im_field_t *fld, float3 p)
{
    float sum = 0.0f, amp = 1.0f;
    for (int o = 0; o < fld->noise_octaves; ++o) {
        float4 off = fld->noise_off[2 * o];
        int3 cell = convert_int3(fld->noise_off[2 * o + 1].xyz);
        sum += amp * im_perlin_at(off.xyz + off.w * p, cell);
        amp *= fld->noise_gain;
    }
    return sum;
}

inline float im_fbm_grad(const im_field_t *fld, float3 p, float3 *grad)
{
    float sum = 0.0f, amp = 1.0f;
    float3 g = (float3)(0.0f);
    for (int o = 0; o < fld->noise_octaves; ++o) {
        float4 off = fld->noise_off[2 * o];
        int3 cell = convert_int3(fld->noise_off[2 * o + 1].xyz);
        float3 go;
        sum += amp * im_perlin_grad_at(off.xyz + off.w * p, cell, &go);
        g += (amp * off.w) * go;
        amp *= fld->noise_gain;
    }
    *grad = g;
    return sum;
}
