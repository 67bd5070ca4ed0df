/* A simulated libcomedi for the tests: the comedilib functions cartpole's comedi backend
 * calls, with comedilib.h's names and signatures, over a card whose subdevices the test
 * lays out (sim_set_subdevice) and whose channels a callback table the test registers
 * (sim_set_callbacks) plays: the rig physics behind them. The library itself keeps what
 * a driver keeps: the subdevices, each digital line's direction (by port on an "8255"
 * subdevice, as the PCI-1751's), the output latches, comedi_errno.
 *
 * Built by tests/hil/comedi_sim/__init__.py with gcc into a private tmp folder. */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <string.h>

typedef unsigned int lsampl_t;
typedef struct { double min; double max; unsigned int unit; } comedi_range;
typedef struct {
    unsigned int insn;
    unsigned int n;
    lsampl_t *data;
    unsigned int subdev;
    unsigned int chanspec;
    unsigned int unused[3];
} comedi_insn;
typedef struct comedi_t_struct { int open; } comedi_t;

#define MAX_SUBDEVICES 8
#define MAX_CHANNELS 64
#define INSN_CONFIG (3 | 0x8000000 | 0x4000000)
#define COMEDI_NOERROR 0x1000

/* What the test supplies: each returns 0 or -errno. */
typedef struct {
    int (*open)(const char *filename);
    int (*data_read)(unsigned int subdev, unsigned int chan, lsampl_t *data);
    int (*data_write)(unsigned int subdev, unsigned int chan, lsampl_t data);
    int (*dio_read)(unsigned int subdev, unsigned int base, unsigned int *bits);
    int (*dio_write)(unsigned int subdev, unsigned int chan, unsigned int bit);
    int (*insn_config)(unsigned int subdev, unsigned int chan, unsigned int n,
                       lsampl_t *data);
} sim_callbacks;

typedef struct {
    int type;
    unsigned int n_channels;
    lsampl_t maxdata;
    comedi_range range;
    int by_port;                          /* 8255: directions set by port */
    unsigned char direction[MAX_CHANNELS];
} sim_subdevice;

static sim_callbacks cb;
static sim_subdevice subdevices[MAX_SUBDEVICES];
static int n_subdevices;
static comedi_t device;
static int last_errno;

/* ---- the test's side ---------------------------------------------------------------- */
void sim_set_callbacks(const sim_callbacks *table) { cb = *table; }

void sim_reset(void) {
    memset(subdevices, 0, sizeof subdevices);
    n_subdevices = 0;
    device.open = 0;
    last_errno = 0;
}

int sim_set_subdevice(unsigned int s, int type, unsigned int n_channels, lsampl_t maxdata,
                      double range_min, double range_max, int by_port) {
    if (s >= MAX_SUBDEVICES || n_channels > MAX_CHANNELS) return -1;
    sim_subdevice *d = &subdevices[s];
    d->type = type;
    d->n_channels = n_channels;
    d->maxdata = maxdata;
    d->range.min = range_min;
    d->range.max = range_max;
    d->range.unit = 0;
    d->by_port = by_port;
    if (s + 1 > (unsigned int)n_subdevices) n_subdevices = s + 1;
    return 0;
}

int sim_is_open(void) { return device.open; }

/* ---- comedilib ------------------------------------------------------------------------ */
static int fail(int err) { last_errno = err; return -1; }

static int ok(comedi_t *it) {
    if (it != &device || !device.open) return fail(EBADF);
    return 0;
}

static int valid(comedi_t *it, unsigned int s, unsigned int c) {
    if (ok(it)) return -1;
    if (s >= (unsigned int)n_subdevices || c >= subdevices[s].n_channels) return fail(EINVAL);
    return 0;
}

static int result(int r) { return r < 0 ? fail(-r) : 0; }

int comedi_errno(void) { return last_errno; }

const char *comedi_strerror(int errnum) {
    if (errnum < COMEDI_NOERROR) return strerror(errnum);
    return "comedi error";
}

void comedi_perror(const char *s) { fprintf(stderr, "%s: %s\n", s, comedi_strerror(last_errno)); }

comedi_t *comedi_open(const char *filename) {
    if (!cb.open) { fail(ENODEV); return NULL; }
    int r = cb.open(filename);
    if (r < 0) { fail(-r); return NULL; }
    device.open = 1;
    return &device;
}

int comedi_close(comedi_t *it) {
    if (ok(it)) return -1;
    device.open = 0;
    return 0;
}

int comedi_get_n_subdevices(comedi_t *it) { return ok(it) ? -1 : n_subdevices; }

int comedi_get_subdevice_type(comedi_t *it, unsigned int s) {
    if (ok(it)) return -1;
    if (s >= (unsigned int)n_subdevices) return fail(EINVAL);
    return subdevices[s].type;
}

int comedi_get_n_channels(comedi_t *it, unsigned int s) {
    if (ok(it)) return -1;
    if (s >= (unsigned int)n_subdevices) return fail(EINVAL);
    return (int)subdevices[s].n_channels;
}

lsampl_t comedi_get_maxdata(comedi_t *it, unsigned int s, unsigned int c) {
    if (valid(it, s, c)) return 0;
    return subdevices[s].maxdata;
}

int comedi_find_range(comedi_t *it, unsigned int s, unsigned int c, unsigned int unit,
                      double min, double max) {
    if (valid(it, s, c)) return -1;
    comedi_range *r = &subdevices[s].range;
    if (r->unit != unit || r->min > min || r->max < max) return fail(EINVAL);
    return 0;
}

comedi_range *comedi_get_range(comedi_t *it, unsigned int s, unsigned int c,
                               unsigned int range) {
    if (valid(it, s, c)) return NULL;
    if (range != 0) { fail(EINVAL); return NULL; }
    return &subdevices[s].range;
}

lsampl_t comedi_from_phys(double data, comedi_range *rng, lsampl_t maxdata) {
    double s = (data - rng->min) / (rng->max - rng->min) * maxdata;
    if (s < 0) s = 0;
    if (s > maxdata) s = maxdata;
    return (lsampl_t)floor(s + 0.5);
}

double comedi_to_phys(lsampl_t data, comedi_range *rng, lsampl_t maxdata) {
    return rng->min + (rng->max - rng->min) * data / maxdata;
}

int comedi_data_read(comedi_t *it, unsigned int s, unsigned int c, unsigned int range,
                     unsigned int aref, lsampl_t *data) {
    if (valid(it, s, c)) return -1;
    (void)range; (void)aref;
    if (result(cb.data_read(s, c, data))) return -1;
    return 1;
}

int comedi_data_write(comedi_t *it, unsigned int s, unsigned int c, unsigned int range,
                      unsigned int aref, lsampl_t data) {
    if (valid(it, s, c)) return -1;
    (void)range; (void)aref;
    if (data > subdevices[s].maxdata) return fail(EINVAL);
    if (result(cb.data_write(s, c, data))) return -1;
    return 1;
}

static void set_direction(sim_subdevice *d, unsigned int c, unsigned int dir) {
    if (!d->by_port) { d->direction[c] = (unsigned char)dir; return; }
    /* 8255 ports: A 0-7, B 8-15, C low 16-19, C high 20-23 (per 24 lines) */
    unsigned int base = c - c % 24, k = c % 24, lo, hi;
    if (k < 8) { lo = 0; hi = 8; } else if (k < 16) { lo = 8; hi = 16; }
    else if (k < 20) { lo = 16; hi = 20; } else { lo = 20; hi = 24; }
    for (unsigned int i = base + lo; i < base + hi && i < d->n_channels; i++)
        d->direction[i] = (unsigned char)dir;
}

int comedi_dio_config(comedi_t *it, unsigned int s, unsigned int c, unsigned int dir) {
    if (valid(it, s, c)) return -1;
    if (dir > 1 || subdevices[s].type != 5) return fail(EINVAL);
    set_direction(&subdevices[s], c, dir);
    return 1;
}

int comedi_dio_get_config(comedi_t *it, unsigned int s, unsigned int c, unsigned int *dir) {
    if (valid(it, s, c)) return -1;
    *dir = subdevices[s].direction[c];
    return 0;
}

int comedi_dio_read(comedi_t *it, unsigned int s, unsigned int c, unsigned int *bit) {
    unsigned int bits;
    if (valid(it, s, c)) return -1;
    if (result(cb.dio_read(s, c - c % 32, &bits))) return -1;
    *bit = bits >> (c % 32) & 1;
    return 1;
}

int comedi_dio_write(comedi_t *it, unsigned int s, unsigned int c, unsigned int bit) {
    if (valid(it, s, c)) return -1;
    if (subdevices[s].type == 5 && subdevices[s].direction[c] != 1) return fail(EINVAL);
    if (result(cb.dio_write(s, c, bit ? 1 : 0))) return -1;
    return 1;
}

int comedi_dio_bitfield2(comedi_t *it, unsigned int s, unsigned int write_mask,
                         unsigned int *bits, unsigned int base_channel) {
    if (valid(it, s, base_channel)) return -1;
    for (unsigned int i = 0; i < 32; i++)
        if (write_mask >> i & 1 &&
            result(cb.dio_write(s, base_channel + i, *bits >> i & 1))) return -1;
    if (result(cb.dio_read(s, base_channel, bits))) return -1;
    return 0;
}

int comedi_do_insn(comedi_t *it, comedi_insn *insn) {
    if (ok(it)) return -1;
    unsigned int s = insn->subdev, c = insn->chanspec & 0xffff;
    if (valid(it, s, c)) return -1;
    if (insn->insn != INSN_CONFIG || insn->n < 1) return fail(EINVAL);
    if (result(cb.insn_config(s, c, insn->n, insn->data))) return -1;
    return (int)insn->n;
}
