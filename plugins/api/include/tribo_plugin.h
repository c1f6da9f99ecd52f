/*
 * tribo_plugin.h: the C ABI between tribod and a friction-model plugin (ABI version 2).
 *
 * The same types as plugins/api/src/abi.rs, field for field; tests/c_abi.rs compiles this
 * header and checks every size and offset against the Rust definitions. See
 * docs/plugin-abi.md for what each function must and must not do.
 *
 * A plugin is a shared object that exports one function, tribo_plugin_entry, returning a
 * pointer to a static tribo_plugin_descriptor. No function may be NULL. estimate runs on
 * the real-time thread: it must not allocate, lock, block or do I/O.
 */
#ifndef TRIBO_PLUGIN_H
#define TRIBO_PLUGIN_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* The ABI version; the first field of the descriptor. */
#define TRIBO_ABI_VERSION 2u

/* The longest descriptor string (name, version, state_format) a host reads, bytes. */
#define TRIBO_MAX_DESCRIPTOR_STRING 4096u

/* Status codes. */
#define TRIBO_STATUS_OK 0
#define TRIBO_STATUS_ERROR 1            /* the call failed; last_error says why */
#define TRIBO_STATUS_PANICKED 2         /* the instance is poisoned */
#define TRIBO_STATUS_BUFFER_TOO_SMALL 3 /* the needed length was written */
#define TRIBO_STATUS_INVALID_ARGUMENT 4 /* a null pointer or invalid argument */

/* Bits of tribo_plugin_descriptor.flags. */
#define TRIBO_MODEL_PASSIVE (1u << 0)    /* F(v) * v >= 0 for every v */
#define TRIBO_MODEL_ADAPTIVE (1u << 1)   /* the output depends on the tick history */
#define TRIBO_MODEL_USES_GAINS (1u << 2) /* re-created when gains or reference change */

/* A borrowed UTF-8 string: pointer and length, no terminator. */
typedef struct tribo_str_ref {
    const uint8_t *ptr;
    size_t len;
} tribo_str_ref;

/* Plant and controller constants a model may use, handed to create (SI units). */
typedef struct tribo_model_context {
    double mass_kg;
    double stiffness_n_per_m;
    double normal_force_n;
    double belt_speed_m_per_s;
    double kp_n_per_m;
    double kd_n_s_per_m;
    double x_ref_m;
    double u_max_n;
    double period_s;
} tribo_model_context;

/* What the model sees each tick. */
typedef struct tribo_tick_input {
    double time_s;
    double period_s;
    double slip_velocity_m_per_s; /* v_r = v0 - x' */
    double position_m;
    double velocity_m_per_s;
    double error_m;               /* e = x - x_ref */
    double error_rate_m_per_s;
    double measured_friction_n;   /* NaN when there is no force sensor */
    double previous_force_n;      /* the force commanded on the previous tick; NaN if none */
    uint32_t flags;               /* TRIBO_TICK_* bits */
    uint32_t reserved;            /* zero */
} tribo_tick_input;

/* Bits of tribo_tick_input.flags. */
#define TRIBO_TICK_HOLD_ADAPTATION (1u << 0) /* leave what was learnt as it is */

/* What the model returns each tick. */
typedef struct tribo_tick_output {
    double friction_n; /* F_hat(v_r), N */
    uint32_t flags;    /* read by no host today: write zero */
    uint32_t reserved; /* zero */
} tribo_tick_output;

typedef int32_t (*tribo_create_fn)(const uint8_t *params, size_t params_len,
                                   const tribo_model_context *context, void **out_instance,
                                   uint8_t *err, size_t err_cap, size_t *err_len);
typedef void (*tribo_destroy_fn)(void *instance);
typedef int32_t (*tribo_estimate_fn)(void *instance, const tribo_tick_input *input,
                                     tribo_tick_output *output);
typedef int32_t (*tribo_reset_fn)(void *instance);
typedef int32_t (*tribo_export_state_fn)(void *instance, uint8_t *buf, size_t cap,
                                         size_t *len);
typedef int32_t (*tribo_import_state_fn)(void *instance, const uint8_t *buf, size_t len);
typedef size_t (*tribo_last_error_fn)(void *instance, uint8_t *buf, size_t cap);
typedef size_t (*tribo_diagnostics_fn)(void *instance, double *out, size_t cap);
typedef int32_t (*tribo_render_state_fn)(const uint8_t *state, size_t state_len, uint8_t *out,
                                         size_t cap, size_t *out_len);

/* The static table tribo_plugin_entry points to. */
typedef struct tribo_plugin_descriptor {
    uint32_t abi_version;      /* TRIBO_ABI_VERSION; always the first field */
    uint32_t descriptor_size;  /* sizeof(tribo_plugin_descriptor) */
    uint32_t context_size;     /* sizeof(tribo_model_context) */
    uint32_t input_size;       /* sizeof(tribo_tick_input) */
    uint32_t output_size;      /* sizeof(tribo_tick_output) */
    uint32_t flags;            /* TRIBO_MODEL_* bits */
    tribo_str_ref name;        /* e.g. "coulomb" */
    tribo_str_ref version;
    tribo_str_ref state_format; /* equal formats can hand state over */
    tribo_create_fn create;
    tribo_destroy_fn destroy;
    tribo_estimate_fn estimate;
    tribo_reset_fn reset;
    tribo_export_state_fn export_state;
    tribo_import_state_fn import_state;
    tribo_last_error_fn last_error;
    tribo_diagnostics_fn diagnostics;
    tribo_render_state_fn render_state; /* may be NULL: the state has no document */
} tribo_plugin_descriptor;

/* The one symbol a plugin exports. */
const tribo_plugin_descriptor *tribo_plugin_entry(void);

/* A string literal as a tribo_str_ref. */
#define TRIBO_STR(literal) {(const uint8_t *)(literal), sizeof(literal) - 1}

#ifdef __cplusplus
}
#endif

#endif /* TRIBO_PLUGIN_H */
